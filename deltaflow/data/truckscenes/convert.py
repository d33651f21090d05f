"""One TruckScenes scene → one HDF5 file: the selected LiDARs merged into the ego frame, 10 Hz, labels
at keyframes.

Frames are the sweeps of the first selected LiDAR (the reference timeline; TruckScenes' LiDARs run at
10 Hz, so nothing is resampled), from the scene's first keyframe on. Each other LiDAR contributes its
sweep closest in time (within half a frame); its points go through its own calibration and ego pose
into the reference sweep's ego frame (the reference uses the reference sweep's pose for all: the same
where the sweeps are simultaneous). ``lidar_id`` is the LiDAR's position in the selection. The truck's
own returns (a box around the ego origin, the reference's 14 × 4 m) are dropped. Ground: the reference's
rule for TruckScenes, linefit with its truckscenes parameters on the ego-frame points, or below
``ground_below_m``.
Keyframes get box labels for the pair (keyframe, next frame): the reference's
(:mod:`deltaflow.data.truckscenes.flow`, default) or the next-box rule of :mod:`deltaflow.data.nuscenes.flow`
(``box_flow``); the others have points, ground and poses only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import Field, field_validator

import deltaflow
from deltaflow.data import schema
from deltaflow.data.checks import check_coordinates, sweep_timing
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ingest.attrs import LogAttrs
from deltaflow.data.ingest.frames import TIME_UNITS, Frame, LogPlan
from deltaflow.data.ingest.writer import LogResult, write_log
from deltaflow.data.nuscenes.flow import NuScenesGTOptions, compute_flow_labels, keyframe_pair_labels
from deltaflow.data.nuscenes.tables import Box, Sweep
from deltaflow.data.truckscenes.flow import reference_flow_labels
from deltaflow.data.truckscenes.tables import LIDARS, TruckScenesError, read_lidar_pcd
from deltaflow.geometry import inverse_se3, transform_points

FRAME_RATE_HZ = 10.0
MAX_SENSOR_OFFSET_US = 50_000      # half a frame: a farther sweep belongs to another frame
ATTR_TIMESTAMP_UNIT = "timestamp_unit"
ATTR_SPLIT = "split"
ATTR_LIDARS = "lidars"


class TruckScenesGTOptions(NuScenesGTOptions):
    """nuScenes' label options plus the LiDAR selection, the truck's own box and the low-point ground rule."""

    lidars: tuple[str, ...] = ("LIDAR_LEFT", "LIDAR_RIGHT")   # the reference's 2 × 64 beams; the first is the timeline
    ego_half_length_m: float = Field(7.0, ge=0.0)    # |x| below this and |y| below half width: the truck's own returns
    ego_half_width_m: float = Field(2.0, ge=0.0)
    ground_below_m: float | None = 0.2               # ego-frame z below this is ground too (None: the fit only)
    box_flow: Literal["reference", "next-box"] = "reference"   # box velocity × Δt (the reference's) or screw motion

    @field_validator("lidars")
    @classmethod
    def _known_lidars(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [name for name in v if name not in LIDARS]
        if not v or unknown or len(set(v)) != len(v):
            raise ValueError(f"lidars must be distinct names of {', '.join(LIDARS)}; got {', '.join(v) or 'none'}")
        return v


@dataclass
class ScenePlan:
    """What one scene's conversion needs (picklable): the sweeps of each selected LiDAR, the boxes."""

    name: str
    split: str
    version: str
    sweeps: dict[str, list[Sweep]]                               # LiDAR → its sweeps, time order
    boxes: dict[str, list[Box]] = field(default_factory=dict)   # keyframe sample token → its boxes
    instance_ids: dict[str, int] = field(default_factory=dict)

    @property
    def num_sweeps(self) -> int:
        return sum(len(s) for s in self.sweeps.values())


def frame_sweeps(plan: ScenePlan, lidars: tuple[str, ...]) -> list[list[Sweep]]:
    """Per frame, the sweep of each LiDAR: the first LiDAR's sweeps from its first keyframe on, and each
    other LiDAR's sweep closest in time (an error beyond half a frame)."""
    where = f"scene {plan.name}"
    for name in lidars:
        if not plan.sweeps.get(name):
            raise TruckScenesError(f"{where}: no {name} sweeps in sample_data.json (--lidars {','.join(lidars)})")
    timeline = plan.sweeps[lidars[0]]
    first_key = next((i for i, s in enumerate(timeline) if s.is_key_frame), None)
    if first_key is None:
        raise TruckScenesError(f"{where}: no {lidars[0]} keyframe in sample_data.json")
    out = []
    for ref in timeline[first_key:]:
        group = [ref]
        for name in lidars[1:]:
            others = plan.sweeps[name]
            stamps = np.array([s.timestamp_us for s in others])
            j = int(np.argmin(np.abs(stamps - ref.timestamp_us)))
            if abs(int(stamps[j]) - ref.timestamp_us) > MAX_SENSOR_OFFSET_US:
                raise TruckScenesError(f"{where}: frame {ref.timestamp_us} ({ref.path.name}): the closest {name} sweep "
                                       f"is {abs(int(stamps[j]) - ref.timestamp_us) / 1000:.1f} ms away "
                                       f"(> {MAX_SENSOR_OFFSET_US / 1000:.0f} ms)")
            group.append(others[j])
        out.append(group)
    return out


def read_frame(group: list[Sweep], options: TruckScenesGTOptions) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame (of the first sweep) float32 points of a frame's sweeps and their lidar_id, checked,
    the truck's own returns removed when asked."""
    ego_SE3_world = inverse_se3(group[0].world_SE3_ego)
    parts, ids = [], []
    for k, sweep in enumerate(group):
        rows = read_lidar_pcd(sweep.path, f" (frame {group[0].timestamp_us})")
        ego_SE3_sensor = sweep.ego_SE3_sensor
        if not np.array_equal(sweep.world_SE3_ego, group[0].world_SE3_ego):   # another time: via the world
            ego_SE3_sensor = ego_SE3_world @ sweep.world_SE3_ego @ ego_SE3_sensor
        points = transform_points(ego_SE3_sensor, rows[:, :3].astype(np.float64)).astype(np.float32)
        check_coordinates(points, f"{sweep.path}", error=TruckScenesError)
        parts.append(points)
        ids.append(np.full(len(points), k, dtype=np.uint8))
    points, lidar_id = np.concatenate(parts), np.concatenate(ids)
    if options.remove_ego_returns:
        keep = ~((np.abs(points[:, 0]) < options.ego_half_length_m) & (np.abs(points[:, 1]) < options.ego_half_width_m))
        points, lidar_id = points[keep], lidar_id[keep]
    if len(points) == 0:
        raise TruckScenesError(f"{group[0].path}: no points (after removing the truck's own returns)")
    return points, lidar_id


def convert_scene(plan: ScenePlan, out_path: str | Path, options: TruckScenesGTOptions | None = None,
                  on_frame: Callable[[], None] | None = None, trust_poses: bool = False) -> LogResult:
    """Write ``out_path`` for one scene; raises TruckScenesError (nothing written) on bad input, also for
    poses that do not fit the sweeps (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    options = options or TruckScenesGTOptions()
    method = resolve_ground_method(options.ground)
    where = f"scene {plan.name}"
    groups = frame_sweeps(plan, options.lidars)
    if len(groups) < 2:
        raise TruckScenesError(f"{where}: {len(groups)} sweep(s) from its first keyframe on: no frame pair")
    refs = [g[0] for g in groups]
    stamps = [s.timestamp_us for s in refs]
    timing = sweep_timing(stamps, lambda i: str(refs[i].path), TIME_UNITS["us"][0], where, error=TruckScenesError)
    for group in groups:                                 # fail before writing anything
        for s in group:
            if not s.path.is_file():
                raise TruckScenesError(f"{s.path}: missing LiDAR point file (sample_data {s.token} of {where}, "
                                       f"frame {group[0].timestamp_us})")

    def frames():
        for group in groups:
            points, lidar_id = read_frame(group, options)
            yield Frame(points, group[0].world_SE3_ego, {schema.LIDAR_ID: lidar_id}, data=group[0])

    attrs = LogAttrs(source=f"truckscenes-{plan.version}:{plan.name}", gt_options=options.model_dump_json(),
                     source_num_sweeps=plan.num_sweeps, frame_rate_hz=FRAME_RATE_HZ, has_eval_mask=True,
                     extra={ATTR_TIMESTAMP_UNIT: "us", ATTR_SPLIT: plan.split, ATTR_LIDARS: ",".join(options.lidars),
                            "deltaflow_version": deltaflow.__version__})
    log = LogPlan(where=where, error=TruckScenesError, stamps=stamps, keys=stamps, names=[s.path.name for s in refs],
                  time_unit="us", attrs=attrs, frames=frames,
                  ground=GroundFit(method, options.ground_threshold_m, vary_seed=False, below_m=options.ground_below_m,
                                   linefit_params="truckscenes" if options.ground_rule == "reference" else "default"),
                  labels=keyframe_pair_labels(plan.boxes, plan.instance_ids, options,
                                              reference_flow_labels if options.box_flow == "reference"
                                              else compute_flow_labels),
                  check_points=lambda i: read_frame(groups[i], options)[0],
                  poses=np.stack([s.world_SE3_ego for s in refs]), timing=timing)
    return write_log(log, out_path, trust_poses=trust_poses, on_frame=on_frame)
