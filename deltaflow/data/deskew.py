"""Motion compensation within a scan (deskewing) from per-point times, for sensor recordings.

A spinning LiDAR takes ~0.1 s per scan: at 10 m/s its last points are measured a metre from its first.
Each point, measured ``dt`` seconds after the scan's reference time (the middle of the scan, as
KISS-ICP deskews), is moved into the sensor frame at that time under a **constant velocity** over the
scan: the motion from this scan's pose to the next one's (the previous one's for the last scan),
scaled to ``dt`` on SE(3) (rotation vector and translation scaled together, the first-order exponential
KISS-ICP uses too).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from deltaflow.geometry import inverse_se3


def scan_velocities(poses: np.ndarray, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per scan (F,), the angular (rotation vector per second) and linear (m/s) velocity in the scan's own
    frame, from the motion to the next scan (the previous one for the last scan)."""
    poses = np.asarray(poses, dtype=np.float64)
    n = len(poses)
    omega, v = np.zeros((n, 3)), np.zeros((n, 3))
    if n < 2:
        return omega, v
    for i in range(n):
        a, b = (i, i + 1) if i + 1 < n else (i - 1, i)
        rel = inverse_se3(poses[a]) @ poses[b]           # frame b in frame a: the motion over one step
        dt = float(times_s[b] - times_s[a])
        if dt <= 0:
            raise ValueError(f"scan times must increase, got {times_s[a]} then {times_s[b]} s")
        omega[i] = Rotation.from_matrix(rel[:3, :3]).as_rotvec() / dt
        v[i] = rel[:3, 3] / dt
    return omega, v


def deskew(points: np.ndarray, dt_s: np.ndarray, omega: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) points measured ``dt_s`` (N,) after the reference time → the sensor frame at that time."""
    p = np.asarray(points, dtype=np.float64)
    dt = np.asarray(dt_s, dtype=np.float64)[:, None]
    rot = Rotation.from_rotvec(dt * omega[None, :])
    return rot.apply(p) + dt * v[None, :]
