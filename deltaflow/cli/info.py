"""``deltaflow info``: version, sparse backend, device, models, and per preset its weights (a preset is a
random initialisation) and the published reference checkpoint configuration it matches; with ``--model``,
where a checkpoint's weights came from and the reference quirks in force."""
from __future__ import annotations

import platform

# Models without learned weights: a preset is all they need.
WEIGHTLESS = ("nsfp", "fastnsf", "icp-flow", "ego-motion")


def register(sub) -> None:
    p = sub.add_parser("info", help="show version, sparse-conv backend, device, presets and their weights")
    p.add_argument("--model", default=None, metavar="CKPT",
                   help="also load this checkpoint and show where its weights came from and its reference quirks")
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    import deltaflow
    from deltaflow.config import list_presets, load_preset_dict
    from deltaflow.models.api import default_device
    from deltaflow.models.reference import published_matches
    from deltaflow.models.registry import build_config, model_names
    from deltaflow.ops.backend import backend_name, spconv_available
    from deltaflow.ops.backend.cpu_kernels import cpu_kernel_name
    from deltaflow.ops.threads import describe_thread_policy

    device = default_device()
    print(f"deltaflow {deltaflow.__version__}")
    print(f"python    {platform.python_version()}  torch {torch.__version__}  threads {torch.get_num_threads()}")
    cuda = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "not available"
    print(f"device    {device} (CUDA: {cuda})")
    print(f"sparse    backend '{backend_name(device)}' on {device}; spconv "
          f"{'installed' if spconv_available() else 'not installed'}")
    print(f"cpu conv  {cpu_kernel_name()}")
    print(f"threads   {describe_thread_policy()}")
    print(f"models    {', '.join(model_names())}")
    print("presets   (weights: random initialisation; pass a checkpoint path to deltaflow.load for trained weights)")
    for name in list_presets():
        section = load_preset_dict(name).get("model")
        if section is None:
            continue
        config = build_config(section)
        matches = published_matches(config)
        if matches:
            note = "matches the published " + "; ".join(matches)
        elif config.name in WEIGHTLESS:
            note = "has no weights (nothing to load)"
        else:
            note = "no published reference checkpoint"
        print(f"  {name:<28} {note}")
    if args.model is not None:
        model = deltaflow.load(args.model, device="cpu")
        print(model.weights.report() if model.weights is not None else f"{args.model}: a preset (random initialisation)")
    return 0
