"""Poses when there are none: LiDAR odometry with KISS-ICP (``pip install kiss-icp``), shared by the
folder reader (``deltaflow preprocess folder --odometry kiss-icp``) and ``deltaflow.FlowStream``.

The first scan's frame is the world frame. KISS-ICP's own defaults are kept except the range (and its
voxel size, which it derives from the range: range / 100) and deskewing, which needs per-point times:
off for scans without them, on for sensor recordings that have them (``deltaflow preprocess ouster``).
The summary says how far the sensor went and flags steps that look like lost registrations (no ground
truth is known here, so it cannot say the drift itself).
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

SUSPICIOUS_STEP = 3.0   # a step this many times the median step (and over 0.5 m) is flagged


def kiss_icp(max_range_m: float = 100.0, where: str = "odometry", deskew: bool = False):
    """A fresh KissICP registration, or a ValueError saying how to install it. ``deskew``: its own
    constant-velocity deskewing, for scans registered with per-point times."""
    try:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise ValueError(f"{where}: KISS-ICP is not installed: pip install kiss-icp (or 'deltaflow[odometry]'), "
                         f"or give poses") from None
    config = load_config(None)            # KISS-ICP's defaults, but for the range and without deskew
    config.data.max_range = float(max_range_m)
    config.mapping.voxel_size = float(max_range_m) / 100.0   # its own rule for the voxel size
    config.data.deskew = bool(deskew)     # only scans with per-point times can be deskewed
    return KissICP(config)


def register(odometry, points: np.ndarray, times_s: np.ndarray | None = None) -> np.ndarray:
    """Register one scan ((N, 3), its own frame; ``times_s`` (N,) the points' times, for a deskewing
    KissICP); its pose (4, 4) world_SE3_scan."""
    finite = np.isfinite(points).all(axis=1)
    if times_s is None:
        stamps = np.zeros(0)
    else:   # KISS-ICP deskews on times normalised to the scan, to its middle (0.5)
        t = np.asarray(times_s, dtype=np.float64)[finite]
        span = float(np.ptp(t)) if len(t) else 0.0
        stamps = (t - t.min()) / span if span > 0 else np.full(len(t), 0.5)
    odometry.register_frame(np.asarray(points[finite], dtype=np.float64), stamps)
    return np.asarray(odometry.last_pose, dtype=np.float64).copy()


def odometry_poses(scans: Iterable[np.ndarray], max_range_m: float = 100.0, where: str = "odometry") -> np.ndarray:
    """(F, 4, 4) poses of the scans, in order."""
    odo = kiss_icp(max_range_m, where)
    return np.stack([register(odo, p) for p in scans])


def trajectory_summary(poses: np.ndarray) -> dict:
    """Path length, per-step motion and the steps that look like lost registrations."""
    poses = np.asarray(poses, dtype=np.float64)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) if len(poses) > 1 else np.zeros(0)
    rel = [np.linalg.inv(a) @ b for a, b in zip(poses[:-1], poses[1:])]
    turns = np.degrees([np.arccos(np.clip((np.trace(r[:3, :3]) - 1) / 2, -1, 1)) for r in rel]) if rel else []
    median = float(np.median(steps)) if len(steps) else 0.0
    flagged = [int(i) + 1 for i in np.nonzero((steps > SUSPICIOUS_STEP * median) & (steps > 0.5))[0]]
    return {"frames": int(len(poses)), "path_m": float(steps.sum()),
            "start_to_end_m": float(np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3])) if len(poses) else 0.0,
            "median_step_m": median, "max_step_m": float(steps.max()) if len(steps) else 0.0,
            "max_turn_deg": float(np.max(turns)) if len(turns) else 0.0, "suspicious_frames": flagged}


def describe_summary(s: dict) -> str:
    line = (f"odometry (KISS-ICP): {s['frames']} frames, path {s['path_m']:.2f} m (start to end {s['start_to_end_m']:.2f} m), "
            f"step median {s['median_step_m']:.3f} m, max {s['max_step_m']:.3f} m, max turn {s['max_turn_deg']:.2f}°")
    if s["suspicious_frames"]:
        line += (f"; {len(s['suspicious_frames'])} step(s) over {SUSPICIOUS_STEP:g}× the median (lost registration?) at "
                 f"frame(s) {', '.join(map(str, s['suspicious_frames'][:10]))}")
    return line
