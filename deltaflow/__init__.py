"""deltaflow: multi-frame LiDAR scene flow (ΔFlow, NeurIPS 2025) and the methods it is compared with.

``import deltaflow`` is light: the subpackages (``deltaflow.data``, ``deltaflow.metrics``,
``deltaflow.models``, ``deltaflow.inference``, …) are imported on first use, so
``deltaflow.metrics.SceneFlowEvaluator`` works after ``import deltaflow`` alone.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

# Imported on first attribute access (PEP 562): torch and h5py load only when needed.
SUBPACKAGES = ("data", "metrics", "models", "inference", "losses", "ops", "sim", "train", "viz")

__all__ = ["__version__", "FlowStream", "ModelSpec", "load", *SUBPACKAGES]


def load(source, **overrides):
    """Load a model from a checkpoint path or a preset name; see :func:`deltaflow.models.api.load`."""
    from deltaflow.models.api import load as _load

    return _load(source, **overrides)


def __getattr__(name: str):
    if name == "FlowStream":   # online inference (deltaflow/inference/stream.py)
        from deltaflow.inference.stream import FlowStream

        return FlowStream
    if name == "ModelSpec":    # a model to load when needed (deltaflow/models/api.py)
        from deltaflow.models.api import ModelSpec

        return ModelSpec
    if name in SUBPACKAGES:
        return importlib.import_module(f"deltaflow.{name}")
    raise AttributeError(f"module 'deltaflow' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(SUBPACKAGES) | {"FlowStream", "ModelSpec"})
