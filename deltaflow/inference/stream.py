"""Online scene flow: push LiDAR scans one at a time, get the flow of the previous scan.

    stream = deltaflow.FlowStream(model)
    for points, pose, stamp in scans:                # pose: 4×4 ego→world, or None for LiDAR odometry
        flow = stream.push(points, pose, stamp)      # None until num_frames scans are buffered
        if flow is not None:
            ...                                      # flow of the scan before this one (stream.flow_timestamp)

The window holds the last ``model.num_frames`` scans (memory bounded by it); each result is exactly
``model.predict`` on that window. Without poses, KISS-ICP (``pip install kiss-icp``) estimates them
online from the scans themselves: the first scan's frame is the world frame.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from deltaflow.data.checks import check_coordinates
from deltaflow.data.odometry import kiss_icp, register
from deltaflow.geometry import check_rigid

MAX_STEP_M = 50.0   # between consecutive scans: 500 m/s at 10 Hz, beyond any vehicle (a unit or frame slip)


@dataclass
class _Scan:
    points: np.ndarray          # (N, 3) float32, own ego frame
    pose: np.ndarray            # (4, 4) float64 ego→world
    timestamp: int | float | None
    ground: np.ndarray | None   # (N,) bool or None


class FlowStream:
    """A sliding window of scans over a model (any ``deltaflow.load`` result)."""

    def __init__(self, model, odometry_max_range: float = 100.0):
        if not hasattr(model, "predict") or not isinstance(getattr(model, "num_frames", None), (int, np.integer)):
            raise TypeError(f"FlowStream needs a loaded model (deltaflow.load(checkpoint or preset)), got "
                            f"{type(model).__name__}")
        self.model = model
        self.window: deque[_Scan] = deque(maxlen=model.num_frames)
        self.odometry_max_range = float(odometry_max_range)
        self._odometry = None            # KissICP when poses come from odometry
        self._poses_given: bool | None = None
        self.flow_timestamp = None       # timestamp of the scan whose flow push() returned last
        self.count = 0                   # scans pushed

    def push(self, points, pose=None, timestamp=None, ground_mask=None) -> np.ndarray | None:
        """Add a scan ((N, ≥3) points in its own ego/sensor frame). Returns the (N_prev, 3) float32 total
        flow of the previous scan once ``num_frames`` scans are buffered, else None."""
        where = f"scan {self.count}" + ("" if timestamp is None else f" (timestamp {timestamp})")
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"{where}: points must have shape (N, 3), got {pts.shape}")
        pts = np.ascontiguousarray(pts[:, :3], dtype=np.float32)
        check_coordinates(pts[np.isfinite(pts).all(axis=1)], f"{where}: points")
        if timestamp is not None and self.window and self.window[-1].timestamp is not None \
                and not timestamp > self.window[-1].timestamp:
            raise ValueError(f"{where}: timestamps must increase (previous {self.window[-1].timestamp})")
        given = pose is not None
        if self._poses_given is not None and given != self._poses_given:
            raise ValueError(f"{where}: the stream started {'with' if self._poses_given else 'without'} poses; give "
                             f"a pose for every scan or for none (then KISS-ICP estimates them)")
        pose = check_rigid(pose, f"{where}: pose") if given else self._odometry_pose(pts, where)
        if self.window:
            step = float(np.linalg.norm(pose[:3, 3] - self.window[-1].pose[:3, 3]))
            if not step <= MAX_STEP_M:
                raise ValueError(f"{where}: the pose is {step:.3g} m from the previous scan's, more than "
                                 f"{MAX_STEP_M:g} m between consecutive scans (500 m/s at 10 Hz): a pose in "
                                 f"another unit or frame, or of another log?")
        ground = None if ground_mask is None else np.asarray(ground_mask, dtype=bool)
        if ground is not None and ground.shape != (len(pts),):
            raise ValueError(f"{where}: ground mask has shape {ground.shape}, expected ({len(pts)},)")
        self._poses_given = given
        self.window.append(_Scan(pts, pose, timestamp, ground))
        self.count += 1
        if len(self.window) < self.window.maxlen:
            return None
        scans = list(self.window)
        grounds = None
        if any(s.ground is not None for s in scans):
            grounds = [np.zeros(len(s.points), bool) if s.ground is None else s.ground for s in scans]
        flow = self.model.predict([s.points for s in scans], [s.pose for s in scans], grounds)
        self.flow_timestamp = scans[-2].timestamp
        return flow

    def _odometry_pose(self, points: np.ndarray, where: str) -> np.ndarray:
        if self._odometry is None:
            self._odometry = kiss_icp(self.odometry_max_range, f"{where} has no pose")
        return register(self._odometry, points)
