"""What a source gives the writer: a plan of its log, then its frames one at a time (memory stays a
frame pair, however long the log)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

from deltaflow.data.checks import SweepTiming
from deltaflow.data.ground import GroundFit
from deltaflow.data.ingest.attrs import LogAttrs

# How a source's timestamps are worded in timing messages, and how many make a second.
TIME_UNITS: dict[str, tuple[Callable[[float], str], float | None]] = {
    "ns": (lambda dt: f"{dt / 1e6:.1f} ms", 1e9),
    "us": (lambda dt: f"{dt / 1e3:.1f} ms", 1e6),
    "number": (lambda dt: f"{dt:g}", None),      # frame numbers of files: no seconds
}


@dataclass
class Frame:
    """One frame as the source parsed it: ego-frame points (written as they are: the source chooses the
    dtype), the pose world_SE3_ego, and what else it has."""

    points: np.ndarray
    pose: np.ndarray
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # further per-frame datasets (lidar_id, eval_mask…)
    ground: np.ndarray | None = None     # from a map raster; None: the log's ground fit
    ground_frame: np.ndarray | None = None   # 4×4 from the points' frame to the one the ground fit works in
    where: str | None = None             # names the frame in a coordinate error; None: the source checked them
    dropped: int = 0                     # NaN/Inf rows the source dropped
    precise: np.ndarray | None = None    # the points at the source's precision, where ``points`` are rounded
                                         # for the file: the ground fit and the poses check use them
    data: Any = None                     # the source's own, for its label rule


# labels(frame t, frame t+1, the datasets of frame t so far: lidar, ground_mask, pose, ego_motion) → the
# pair's datasets, or None for a frame that gets none, not even its ego motion (nuScenes between keyframes).
LabelRule = Callable[[Frame, Frame, "dict[str, np.ndarray]"], "dict[str, np.ndarray] | None"]


@dataclass
class LogPlan:
    """One log, before any frame is written: its times (checked), names, attributes and rules."""

    where: str                           # prefixes every message about the log
    error: type[ValueError]              # what bad input raises (one line)
    stamps: list[int]                    # frame times in reading order
    keys: list[int | str]                # HDF5 group keys
    names: list[str]                     # frames in messages
    time_unit: str                       # key of TIME_UNITS
    attrs: LogAttrs
    frames: Callable[[], Iterator[Frame]]   # the write pass, in the order of ``stamps``
    ground: GroundFit
    labels: LabelRule | None = None
    # Random access to a frame's points: the poses check runs before anything is written (fails fast);
    # None: the checked frames are kept while the log streams by and checked before the file is committed.
    check_points: Callable[[int], np.ndarray] | None = None
    poses: np.ndarray | None = None      # every pose, where ``check_points`` is given
    timing: SweepTiming | None = None    # where the source checked the times itself
    desc: str = "frames"                 # progress bar label
