"""The file of whole-sequence predictions (FLOWS.h5) that ``deltaflow predict DATA`` writes and
``deltaflow eval``/``submit --predictions FLOWS.h5`` read.

One group per log (its log id), in it one group per sweep (its timestamp) holding ``flow`` (N, 3)
float32: the total flow (ego motion included, metres per frame) of every point of that sweep, NaN rows
where the point was NaN/Inf. File attributes: ``deltaflow_file = "predictions"``, the version, the model
and its settings.
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

FLOW = "flow"
ATTR_KIND = "deltaflow_file"
KIND = "predictions"
ATTR_SETTINGS = "settings"
VERSION = 1


def is_prediction_file(path: str | Path) -> bool:
    path = Path(path)
    if path.suffix != ".h5" or not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as h5:
            return h5.attrs.get(ATTR_KIND) == KIND
    except OSError:
        return False


def read_prediction(h5: h5py.File, log_id: str, ts: int, path: str | Path) -> np.ndarray:
    """The flow of sweep ``ts`` of log ``log_id``, or a ValueError naming the file and what is missing."""
    if log_id not in h5:
        have = ", ".join(sorted(h5)[:5])
        raise ValueError(f"{path}: no log {log_id!r} (it has {have or 'none'}): predict this folder's logs with "
                         f"`deltaflow predict DATA --model CKPT -o {path}`")
    group = h5[log_id]
    if str(ts) not in group or FLOW not in group[str(ts)]:
        raise ValueError(f"{path}: log {log_id} has no flow for frame {ts}")
    return group[str(ts)][FLOW][()]
