"""Sensor recordings (Ouster, Velodyne) → one HDF5 log: the steps every recording reader shares once
its decoder has turned packets into timed scans.

1. A first pass over the decoded scans: their times, the coordinate checks and, with
   ``odometry="kiss-icp"``, KISS-ICP fed the per-point times (its own deskewing). Memory stays one scan.
2. Poses: from the odometry, or a poses file (one world_SE3_sensor per scan at its reference time, in
   the folder reader's text or .npy formats).
3. A second pass: each scan deskewed to its reference time under the poses' constant velocity
   (:mod:`deltaflow.data.deskew`, unless ``deskew=False``), ground, ego motion, written; the scans of
   the poses check are kept, and the check (:mod:`deltaflow.data.pose_check`) runs before the file is
   committed, so poses that do not fit leave no file.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from tqdm import tqdm

from deltaflow.atomic_write import discard
from deltaflow.data import schema
from deltaflow.data.checks import check_coordinates, sweep_timing
from deltaflow.data.deskew import deskew as deskew_points, scan_velocities
from deltaflow.data.folder import read_poses
from deltaflow.data.ground_fit import describe_ground, ground_mask, resolve_ground_method
from deltaflow.data.h5io import LogWriter, segment_starts_attr
from deltaflow.data.pose_check import pair_positions, verify_poses
from deltaflow.geometry import relative_pose


@dataclass
class TimedScan:
    """One decoded scan: points in the sensor frame as measured, each with its time."""

    name: str                # how messages name it ("frame 1795", "scan 3")
    stamp_ns: int            # reference time: the middle of the scan
    points: np.ndarray       # (N, 3) float64, sensor frame
    dt_s: np.ndarray         # (N,) seconds after stamp_ns (negative before it)


def mid_scan(times_s: np.ndarray) -> float:
    """The reference time of a scan whose points were measured at ``times_s``: the middle of their span."""
    return 0.5 * (float(np.min(times_s)) + float(np.max(times_s)))


def write_recording(scans: Callable[[], Iterator[TimedScan]], out_path: str | Path, *, source: str, where: str,
                    error: type[ValueError], poses_path: str | Path | None = None, odometry: str | None = None,
                    odometry_max_range_m: float = 100.0, deskew: bool = True, ground: str = "auto",
                    ground_threshold_m: float = 0.3, trust_poses: bool = False, progress: bool = True,
                    seed: int = 0) -> dict:
    """``scans()`` yields the recording's scans afresh on each call (two passes). Returns a summary dict
    (scans, points, segments, poses check, odometry trajectory, ground, seconds, frames/s, the largest
    motion within one scan that deskewing took out). Bad input raises ``error`` (one line) and leaves no
    file at ``out_path``."""
    out_path = Path(out_path)
    if (poses_path is None) == (odometry is None):
        raise error(f"{where}: give exactly one pose source: --poses FILE or --odometry kiss-icp")
    if odometry not in (None, "kiss-icp"):
        raise ValueError(f"odometry must be 'kiss-icp', got {odometry!r}")
    ground = resolve_ground_method(ground)
    t0 = time.perf_counter()
    try:
        return _write(scans, out_path, source, where, error, poses_path, odometry, odometry_max_range_m, deskew,
                      ground, ground_threshold_m, trust_poses, progress, seed, t0)
    except Exception:
        discard(out_path)   # an earlier result is no longer what the recording gives
        raise


def _write(scans, out_path, source, where, error, poses_path, odometry, odometry_max_range_m, deskew, ground,
           ground_threshold_m, trust_poses, progress, seed, t0) -> dict:
    stamps, names, spans = [], [], []
    odo = odo_poses = None
    if odometry is not None:
        from deltaflow.data.odometry import kiss_icp, register

        odo, odo_poses = kiss_icp(odometry_max_range_m, where, deskew=deskew), []
    for s in tqdm(scans(), desc="decode", unit="scan", disable=not progress):
        check_coordinates(s.points, f"{where} {s.name}", error=error)
        stamps.append(s.stamp_ns)
        names.append(s.name)
        spans.append(float(np.ptp(s.dt_s)) if len(s.dt_s) else 0.0)
        if odo is not None:
            odo_poses.append(register(odo, s.points, s.dt_s if deskew else None))
    if len(stamps) < 2:
        raise error(f"{where}: {len(stamps)} scan(s) with returns: a log needs at least two")
    timing = sweep_timing(stamps, lambda i: names[i], lambda dt: f"{dt / 1e6:.1f} ms", where, error)
    trajectory = None
    if odo is not None:
        from deltaflow.data.odometry import trajectory_summary

        poses = np.stack(odo_poses)
        trajectory = trajectory_summary(poses)
        pose_source = f"kiss-icp (max range {odometry_max_range_m:g} m{', deskewed' if deskew else ''})"
    else:
        poses = read_poses(Path(poses_path), [Path(n) for n in names])
        pose_source = f"poses file {Path(poses_path).name}"
    omega, v = scan_velocities(poses, (np.asarray(stamps, dtype=np.float64) - stamps[0]) / 1e9)
    pairs = pair_positions(len(stamps), timing.has_successor)
    checked, kept = {*pairs, *(i + 1 for i in pairs)}, {}
    attrs = {
        schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION, schema.ATTR_FRAME: "ego", schema.ATTR_UNITS: "m",
        schema.ATTR_FRAME_RATE: float(1e9 / timing.nominal_interval),
        schema.ATTR_MEASURED_INTERVAL_S: timing.nominal_interval / 1e9,
        schema.ATTR_SOURCE: source,
        schema.ATTR_GT_OPTIONS: f'{{"ground": "{ground}", "ground_threshold_m": {ground_threshold_m}, '
                                f'"deskew": {str(bool(deskew)).lower()}}}',
        schema.ATTR_SOURCE_NUM_SWEEPS: len(stamps),
        schema.ATTR_SEGMENT_STARTS: segment_starts_attr([stamps[i] for i in timing.starts]),
        schema.ATTR_POSE_SOURCE: pose_source,
    }
    points = fallbacks = 0
    with LogWriter(out_path, attrs) as w:
        for i, s in enumerate(tqdm(scans(), total=len(stamps), desc="scans", disable=not progress)):
            if i >= len(stamps) or s.stamp_ns != stamps[i]:
                raise error(f"{where}: {s.name} decoded differently on the second pass")
            xyz = deskew_points(s.points, s.dt_s, omega[i], v[i]) if deskew else s.points
            pts = xyz.astype(np.float32)
            if i in checked:
                kept[i] = pts
            gm, used = ground_mask(pts, ground, ground_threshold_m, seed=seed + i)
            fallbacks += used != ground
            arrays = {schema.LIDAR: pts, schema.GROUND_MASK: gm, schema.POSE: poses[i],
                      schema.LIDAR_DT: s.dt_s.astype(np.float32)}
            if timing.has_successor(i):
                arrays[schema.EGO_MOTION] = relative_pose(poses[i + 1], poses[i])
            w.add_frame(s.stamp_ns, arrays)
            points += len(pts)
        # before the file is committed: poses that do not fit leave no file
        check = verify_poses(kept.__getitem__, poses, pairs, names=names, where=where, trust=trust_poses, error=error)
        w.attrs_update({schema.ATTR_POSE_CHECK: check.summary()})
    seconds = time.perf_counter() - t0
    return {"scans": len(stamps), "points": points, "segments": timing.num_segments, "nan_points_dropped": 0,
            "odometry": trajectory, "ground": describe_ground(ground, fallbacks, len(stamps)), "seconds": seconds,
            "frames_per_s": len(stamps) / seconds, "out": str(out_path), "pose_check": check.summary(),
            "pose_source": pose_source, "deskew": bool(deskew),
            # how far the sensor moved during its longest scan: the most deskewing corrected
            "max_skew_m": float(np.linalg.norm(v, axis=1).max() * max(spans)) if deskew else 0.0}
