"""Options shared by the commands that load a model (``predict``, ``eval``, ``submit``): device, ego precision
and thread policy, and the one place that turns them into a model (a ``ModelSpec``, loaded when the command
needs it) and prints where its weights came from."""
from __future__ import annotations

from deltaflow.geometry import EGO_PRECISIONS
from deltaflow.ops.threads import THREAD_POLICIES


def add_model_options(p) -> None:
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (default: CUDA when present)")
    p.add_argument("--ego-precision", choices=EGO_PRECISIONS, default=None,
                   help="float64: exact ego motion (the model's default); reference: the reference's float32 "
                        "arithmetic, to reproduce a reference checkpoint's outputs on every point")
    p.add_argument("--thread-policy", choices=THREAD_POLICIES, default="auto",
                   help="auto (default): each forward runs only on the cores other processes leave free (fast on a "
                        "busy machine); fixed: always torch's thread count")


def model_overrides(args, **more) -> dict:
    out = {k: v for k, v in more.items() if v is not None}
    if getattr(args, "ego_precision", None) is not None:
        out["ego_precision"] = args.ego_precision
    return out


def model_spec(args, source, **overrides):
    """The command's model as a ``deltaflow.ModelSpec``: its options; loading it sets the command's thread
    policy and prints the weights' provenance."""
    from deltaflow.models.api import ModelSpec

    def loaded(model) -> None:
        from deltaflow.ops.threads import set_thread_policy

        set_thread_policy(args.thread_policy)   # this command's process only
        if model.weights is not None:
            print(model.weights.report())
        else:
            print(f"weights: none ({source} is a preset: random initialisation)")

    return ModelSpec(source, device=args.device, overrides=model_overrides(args, **overrides), on_load=loaded)


def load_model(args, source, **overrides):
    """``deltaflow.load(source)`` with the command's options; prints the weights' provenance."""
    return model_spec(args, source, **overrides).load()
