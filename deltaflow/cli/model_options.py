"""Options shared by the commands that load a model (``predict``, ``eval``): device and ego precision,
and the one place that loads it and prints where its weights came from."""
from __future__ import annotations

from deltaflow.geometry import EGO_PRECISIONS


def add_model_options(p) -> None:
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (default: CUDA when present)")
    p.add_argument("--ego-precision", choices=EGO_PRECISIONS, default=None,
                   help="float64: exact ego motion (the model's default); reference: the reference's float32 "
                        "arithmetic, to reproduce a reference checkpoint's outputs on every point")


def model_overrides(args, **more) -> dict:
    out = {k: v for k, v in more.items() if v is not None}
    if getattr(args, "ego_precision", None) is not None:
        out["ego_precision"] = args.ego_precision
    return out


def load_model(args, source, **overrides):
    """``deltaflow.load(source)`` with the command's options; prints the weights' provenance."""
    import deltaflow

    model = deltaflow.load(source, device=args.device, **model_overrides(args, **overrides))
    if model.weights is not None:
        print(model.weights.report())
    else:
        print(f"weights: none ({source} is a preset: random initialisation)")
    return model
