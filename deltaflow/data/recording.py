"""Sensor recordings (Ouster, Velodyne) → one HDF5 log: the steps every recording reader shares once
its decoder has turned packets into timed scans.

1. A first pass over the decoded scans: their times, the coordinate checks and, with
   ``odometry="kiss-icp"``, KISS-ICP fed the per-point times (its own deskewing). Memory stays one scan.
2. Poses: from the odometry, or a poses file (one world_SE3_sensor per scan at its reference time, in
   the folder reader's text or .npy formats).
3. A second pass: each scan deskewed to its reference time under the poses' constant velocity
   (:mod:`deltaflow.data.deskew`, unless ``deskew=False``), handed to the one writer
   (:mod:`deltaflow.data.ingest.writer`: ground, ego motion, the poses check before the file is
   committed, so poses that do not fit leave no file).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from tqdm import tqdm

from deltaflow.data import schema
from deltaflow.data.checks import check_coordinates, sweep_timing
from deltaflow.data.deskew import deskew as deskew_points, scan_velocities
from deltaflow.data.folder import read_poses
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ingest.attrs import FitGroundOptions, LogAttrs
from deltaflow.data.ingest.frames import TIME_UNITS, Frame, LogPlan
from deltaflow.data.ingest.writer import replacing, write_log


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
    with replacing(out_path):   # an earlier result is no longer what the recording gives
        plan, extra = _plan(scans, source, where, error, poses_path, odometry, odometry_max_range_m, deskew,
                            GroundFit(ground, ground_threshold_m, seed), progress)
        result = write_log(plan, out_path, trust_poses=trust_poses, progress=progress)
    result.seconds = time.perf_counter() - t0
    return result.summary(scans=result.frames, **extra)


def _plan(scans, source, where, error, poses_path, odometry, odometry_max_range_m, deskew, ground: GroundFit,
          progress) -> tuple[LogPlan, dict]:
    """The first pass (times, checks, odometry) → the plan of the second, and the summary's extra figures."""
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
    timing = sweep_timing(stamps, lambda i: names[i], TIME_UNITS["ns"][0], where, error)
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

    def second_pass():
        for i, s in enumerate(scans()):
            if i >= len(stamps) or s.stamp_ns != stamps[i]:
                raise error(f"{where}: {s.name} decoded differently on the second pass")
            xyz = deskew_points(s.points, s.dt_s, omega[i], v[i]) if deskew else s.points
            yield Frame(xyz.astype(np.float32), poses[i], {schema.LIDAR_DT: s.dt_s.astype(np.float32)})

    attrs = LogAttrs(source=source, source_num_sweeps=len(stamps), pose_source=pose_source,
                     gt_options=FitGroundOptions(ground=ground.method, ground_threshold_m=ground.threshold_m,
                                                 deskew=bool(deskew)).model_dump_json())
    plan = LogPlan(where=where, error=error, stamps=stamps, keys=stamps, names=names, time_unit="ns", attrs=attrs,
                   frames=second_pass, ground=ground, timing=timing, desc="scans")
    # how far the sensor moved during its longest scan: the most deskewing corrected
    max_skew = float(np.linalg.norm(v, axis=1).max() * max(spans)) if deskew else 0.0
    return plan, {"odometry": trajectory, "deskew": bool(deskew), "max_skew_m": max_skew}
