"""One nuScenes scene → one HDF5 file: LIDAR_TOP resampled 20 → 10 Hz, labels at keyframes.

Resampling (the reference's rule, by time rather than by sweep count): the scene starts at its
first keyframe; every keyframe is kept; between keyframes a sweep is kept when it is ≥ 75 ms after
the last kept one and ≥ 75 ms before the next keyframe, which at 20 Hz keeps every second sweep,
0.1 s apart. A keyframe (t0) with a kept successor (t1, 0.1 s later) gets the labels of
:mod:`deltaflow.data.nuscenes.flow`; the others have points, ground and poses only, as in the
reference (train: 27,392 labelled of 137,575 frames). Points are moved from the LIDAR_TOP frame into
the ego frame (``world_SE3_ego`` poses, as every deltaflow file); the ego's own roof returns are
dropped. Ground: the reference's rule, in the LIDAR_TOP frame (docs/nuscenes.md). Labelled frames also
get ``eval_mask`` = not ground (no official masks exist), so the eval
index is every labelled keyframe. Group keys are the nuScenes timestamps in microseconds.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

import deltaflow
from deltaflow.data.checks import check_coordinates, sweep_timing
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ingest.attrs import LogAttrs
from deltaflow.data.ingest.frames import TIME_UNITS, Frame, LogPlan
from deltaflow.data.ingest.writer import LogResult, write_log
from deltaflow.data.nuscenes.flow import NuScenesGTOptions, ego_return_mask, keyframe_pair_labels
from deltaflow.data.nuscenes.tables import Box, NuScenesError, Sweep, read_pcd_bin, sensor_to_ego
from deltaflow.geometry import inverse_se3

FRAME_RATE_HZ = 10.0
GROUND_BELOW_SENSOR_M = -1.82   # the reference's rule: LIDAR_TOP-frame z below this is ground too
MIN_SPACING_US = 75_000      # kept sweeps are ≥ 75 ms apart: every second one of a 20 Hz stream
ATTR_TIMESTAMP_UNIT = "timestamp_unit"
ATTR_SPLIT = "split"


@dataclass
class ScenePlan:
    """What one scene's conversion needs (picklable: built once from the tables, sent to a worker)."""

    name: str
    split: str
    version: str
    sweeps: list[Sweep]                                  # every LIDAR_TOP sweep, time order
    boxes: dict[str, list[Box]] = field(default_factory=dict)   # keyframe sample token → its boxes
    instance_ids: dict[str, int] = field(default_factory=dict)  # instance token → 1-based id


def resample_10hz(timestamps_us: list[int], is_key_frame: list[bool]) -> list[int]:
    """Positions of the sweeps kept: from the first keyframe, every keyframe, and in between the
    sweeps ≥ 75 ms after the last kept one and ≥ 75 ms before the next keyframe."""
    keys = [i for i, k in enumerate(is_key_frame) if k]
    if not keys:
        return []
    kept = []
    next_key = iter(keys[1:] + [None])
    upcoming = keys[0]
    for i in range(keys[0], len(timestamps_us)):
        if i == upcoming:
            kept.append(i)
            upcoming = next(next_key)
            continue
        t = timestamps_us[i]
        far_from_last = t - timestamps_us[kept[-1]] >= MIN_SPACING_US
        far_from_next = upcoming is None or timestamps_us[upcoming] - t >= MIN_SPACING_US
        if far_from_last and far_from_next:
            kept.append(i)
    return kept


def read_frame(sweep: Sweep, options: NuScenesGTOptions) -> np.ndarray:
    """Ego-frame float32 points of a sweep, checked, the ego's own returns removed when asked."""
    rows = read_pcd_bin(sweep.path)
    points = sensor_to_ego(rows, sweep.ego_SE3_sensor)
    check_coordinates(points, f"{sweep.path}", error=NuScenesError)
    if options.remove_ego_returns:
        points = points[~ego_return_mask(points, sweep.ego_SE3_sensor)]
    if len(points) == 0:
        raise NuScenesError(f"{sweep.path}: no points (after removing the ego's own returns)")
    return points


def convert_scene(plan: ScenePlan, out_path: str | Path, options: NuScenesGTOptions | None = None,
                  on_frame: Callable[[], None] | None = None, trust_poses: bool = False) -> LogResult:
    """Write ``out_path`` for one scene; raises NuScenesError (nothing written) on bad input, also for poses
    that do not fit the sweeps (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    options = options or NuScenesGTOptions()
    method = resolve_ground_method(options.ground)
    where = f"scene {plan.name}"
    all_stamps = [s.timestamp_us for s in plan.sweeps]
    sweep_timing(all_stamps, lambda i: str(plan.sweeps[i].path), TIME_UNITS["us"][0], where,
                 error=NuScenesError)   # duplicated or disordered sweeps are errors
    kept = resample_10hz(all_stamps, [s.is_key_frame for s in plan.sweeps])
    if len(kept) < 2:
        raise NuScenesError(f"{where}: {len(kept)} sweep(s) from its first keyframe on: no frame pair")
    sweeps = [plan.sweeps[i] for i in kept]
    stamps = [s.timestamp_us for s in sweeps]
    timing = sweep_timing(stamps, lambda i: str(sweeps[i].path), TIME_UNITS["us"][0], where, error=NuScenesError)
    for s in sweeps:                                 # fail before writing anything
        if not s.path.is_file():
            raise NuScenesError(f"{s.path}: missing LIDAR_TOP point file (sample_data {s.token} of {where})")

    reference_ground = options.ground_rule == "reference"

    def frames():
        for s in sweeps:    # the reference's ground: in the LIDAR_TOP frame
            yield Frame(read_frame(s, options), s.world_SE3_ego, data=s,
                        ground_frame=inverse_se3(s.ego_SE3_sensor) if reference_ground else None)

    attrs = LogAttrs(source=f"nuscenes-{plan.version}:{plan.name}", gt_options=options.model_dump_json(),
                     source_num_sweeps=len(plan.sweeps), frame_rate_hz=FRAME_RATE_HZ, has_eval_mask=True,
                     extra={ATTR_TIMESTAMP_UNIT: "us", ATTR_SPLIT: plan.split,
                            "deltaflow_version": deltaflow.__version__})
    log = LogPlan(where=where, error=NuScenesError, stamps=stamps, keys=stamps, names=[s.path.name for s in sweeps],
                  time_unit="us", attrs=attrs, frames=frames,
                  ground=GroundFit(method, options.ground_threshold_m, vary_seed=False,
                                   linefit_params="nuscenes" if reference_ground else "default",
                                   below_m=GROUND_BELOW_SENSOR_M if reference_ground else None),
                  labels=keyframe_pair_labels(plan.boxes, plan.instance_ids, options),
                  check_points=lambda i: read_frame(sweeps[i], options),
                  poses=np.stack([s.world_SE3_ego for s in sweeps]), timing=timing)
    return write_log(log, out_path, trust_poses=trust_poses, on_frame=on_frame)
