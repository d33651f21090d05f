"""Data: readers per source (AV2 logs, folders of point files), preprocessing into versioned HDF5 logs,
the frame index and the training/eval dataset. Names are imported on first use (the preprocessing
workers import submodules of this package without torch)."""
from __future__ import annotations

import importlib

# name → module that defines it
_EXPORTS = {
    "SceneFlowDataset": "deltaflow.data.dataset",
    "collate": "deltaflow.data.dataset",
    "open_log": "deltaflow.data.h5io",
    "LogReader": "deltaflow.data.h5io",
    "LogWriter": "deltaflow.data.h5io",
    "H5FormatError": "deltaflow.data.h5io",
    "build_index": "deltaflow.data.index",
    "FrameIndex": "deltaflow.data.index",
    "preprocess_av2": "deltaflow.data.av2.preprocess",
    "preprocess_nuscenes": "deltaflow.data.nuscenes.preprocess",
    "preprocess_folder": "deltaflow.data.folder",
    "read_points": "deltaflow.data.folder",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'deltaflow.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
