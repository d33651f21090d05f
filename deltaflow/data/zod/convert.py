"""One ZOD sequence → one HDF5 file, by the reference's rule (OpenSceneFlow ``extract_zod.py``).

Frames are every ``camera_stride``-th front-camera frame (the reference: every 4th); each takes the LiDAR
scan closest in time, moved rigidly by the ego motion from the scan's core time to the camera time
(the devkit's ``get_compensated_lidar``), in the LiDAR frame, with the pose world_SE3_lidar at the
camera time (the reference's ``ego_motion.get_poses(t) @ lidar extrinsics``). Only the 128-beam
VLS-128 is kept (diodes 0-127; the two 16-beam short-range units, diodes 128-159, on request as
lidar_id 1 and 2); the car's own returns are dropped as the devkit does on reading. The stride starts
at the keyframe's camera frame (the reference starts at the first), so the annotated frame is a frame.
Ground: the fit (linefit). Labels: none, as the reference, or the keyframe's (:mod:`.labels`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import Field

import deltaflow
from deltaflow.data import schema
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ingest.attrs import LogAttrs
from deltaflow.data.ingest.frames import Frame, LogPlan
from deltaflow.data.ingest.writer import LogResult, write_log
from deltaflow.data.nuscenes.flow import NuScenesGTOptions
from deltaflow.data.zod.categories import av2_category
from deltaflow.data.zod.labels import keyframe_pair_labels
from deltaflow.data.zod.records import SequenceInfo, ZodError, time_us
from deltaflow.data.zod.sensors import EgoMotion, read_lidar_extrinsics, read_objects, read_scan
from deltaflow.geometry import inverse_se3, transform_points

LONG_RANGE_DIODES = 128                      # VLS-128: diodes 0-127
SHORT_RANGE_DIODES = ((128, 144), (144, 160))   # the two 16-beam units, lidar_id 1 and 2


class ZodOptions(NuScenesGTOptions):
    """nuScenes' label options plus ZOD's: which sub-dataset, the frame stride, the short-range LiDARs
    and the label rule; recorded in each file's ``gt_options``."""

    subset: Literal["sequences", "drives"] = "sequences"
    camera_stride: int = Field(4, ge=1)            # every n-th front-camera frame is a frame (the reference: 4)
    short_range_lidars: bool = False               # keep diodes 128-159 (the reference: the VLS-128 only)
    labels: Literal["none", "keyframe"] = "none"   # the reference writes none


@dataclass
class FrameSource:
    """Frame i: its camera time and the scan it takes."""

    time_us: int
    scan: Path
    scan_core_us: int


def frame_sources(info: SequenceInfo, stride: int) -> tuple[list[FrameSource], int]:
    """The frames (every ``stride``-th camera frame from the keyframe's, both ways) and the keyframe's position."""
    cams = np.array(info.camera_us)
    key_cam = int(np.argmin(np.abs(cams - info.keyframe_us)))
    chosen = cams[key_cam % stride::stride]
    scan_us = np.array([t for _, t in info.lidar])
    out = []
    for t in chosen:
        path = info.lidar[int(np.argmin(np.abs(scan_us - t)))][0]
        out.append(FrameSource(int(t), path, time_us(path.stem.split("_")[-1], f"{path}: the time in the file name")))
    return out, key_cam // stride


class SequenceReader:
    """A sequence's calibration and ego motion, and its frames as the reference makes them."""

    def __init__(self, info: SequenceInfo, options: ZodOptions):
        self.info, self.options = info, options
        if not info.calibration.parent.is_dir():
            raise ZodError(f"{info.calibration.parent}: missing sequence folder ({info.where}, listed in "
                           f"{info.listed_in.split(': ')[0]})")
        self.ego_SE3_lidar = read_lidar_extrinsics(info.calibration)
        self.ego = EgoMotion(info.ego_motion)
        self.sources, self.key_index = frame_sources(info, options.camera_stride)
        self.poses = np.stack([self.world_SE3_lidar(s.time_us, self.name(i)) for i, s in enumerate(self.sources)])
        for i, s in enumerate(self.sources):       # fail before writing: every scan there, every time covered
            if not s.scan.is_file():
                raise ZodError(f"{s.scan}: missing LiDAR scan ({self.name(i)}; lidar_frames of {info.where})")
            self.world_SE3_lidar(s.scan_core_us, f"{self.name(i)}'s scan")

    def name(self, i: int) -> str:
        return f"{self.info.where}, frame {self.sources[i].time_us}"

    def world_SE3_lidar(self, t_us: int, frame: str) -> np.ndarray:
        return self.ego.pose_at(t_us, frame) @ self.ego_SE3_lidar

    def read(self, i: int) -> Frame:
        """Frame i: the scan moved to the camera time (float64 in ``precise``), lidar_id, lidar_dt."""
        s = self.sources[i]
        scan = read_scan(s.scan, self.name(i), remove_ego_returns=self.options.remove_ego_returns)
        lidar_id = np.zeros(len(scan.diode), dtype=np.uint8)
        for k, (lo, hi) in enumerate(SHORT_RANGE_DIODES, start=1):
            lidar_id[(scan.diode >= lo) & (scan.diode < hi)] = k
        if (scan.diode >= SHORT_RANGE_DIODES[-1][1]).any():
            raise ZodError(f"{s.scan} ({self.name(i)}): field 'diode_index' holds {int(scan.diode.max())}; ZOD's "
                           f"LiDARs have diodes 0-{SHORT_RANGE_DIODES[-1][1] - 1}")
        keep = np.ones(len(lidar_id), dtype=bool) if self.options.short_range_lidars else lidar_id == 0
        to_frame = inverse_se3(self.poses[i]) @ self.world_SE3_lidar(s.scan_core_us, f"{self.name(i)}'s scan")
        precise = transform_points(to_frame, scan.points[keep].astype(np.float64))
        if len(precise) == 0:
            raise ZodError(f"{s.scan} ({self.name(i)}): no points (after dropping the car's own returns)")
        dt = (scan.offset_us[keep] * 1e-6).astype(np.float32)      # after the core time (the reference's lidar_dt)
        return Frame(precise.astype(np.float32), self.poses[i], {schema.LIDAR_ID: lidar_id[keep], schema.LIDAR_DT: dt},
                     precise=precise, data=i)

    def labels(self):
        """The label rule of ``options.labels`` (None: ego motion only)."""
        if self.options.labels == "none":
            return None
        if self.info.objects is None:
            raise ZodError(f"{self.info.listed_in}: --labels keyframe, but the sequence has no "
                           f"'annotations.object_detection'")
        boxes = read_objects(self.info.objects)
        for box in boxes:                           # an unknown class fails before anything is written
            try:
                av2_category(box.name, box.object_type, box.with_rider)
            except ValueError as err:
                raise ZodError(f"{self.info.objects}: object {box.uuid}: field 'class'/'type': {err}") from None
        key_pose = self.world_SE3_lidar(self.info.keyframe_us, "the keyframe")
        frame_SE3_key = inverse_se3(self.poses[self.key_index]) @ key_pose
        return keyframe_pair_labels(self.key_index, boxes, frame_SE3_key, self.options)


def convert_sequence(info: SequenceInfo, out_path: str | Path, options: ZodOptions | None = None,
                     on_frame: Callable[[], None] | None = None, trust_poses: bool = False) -> LogResult:
    """Write ``out_path`` for one sequence; raises ZodError (nothing written) on bad input, also for poses
    that do not fit the scans (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    options = options or ZodOptions()
    reader = SequenceReader(info, options)
    if len(reader.sources) < 2:
        raise ZodError(f"{info.where}: {len(reader.sources)} frame(s) at camera stride {options.camera_stride}: "
                       f"no frame pair")
    stamps = [s.time_us for s in reader.sources]
    attrs = LogAttrs(source=f"zod-{options.subset}-{info.version}:{info.name}", gt_options=options.model_dump_json(),
                     source_num_sweeps=len(info.lidar), pose_source="ego_motion.json",
                     extra={schema.ATTR_FRAME: "lidar", schema.ATTR_SENSOR_ORIGIN: np.zeros(3),
                            "timestamp_unit": "us", "split": info.split, "keyframe_us": info.keyframe_us,
                            "deltaflow_version": deltaflow.__version__})
    log = LogPlan(where=info.where, error=ZodError, stamps=stamps, keys=stamps, names=[str(s.scan) for s in reader.sources],
                  time_unit="us", attrs=attrs, frames=lambda: (reader.read(i) for i in range(len(stamps))),
                  ground=GroundFit(resolve_ground_method(options.ground), options.ground_threshold_m, vary_seed=False,
                                   linefit_params="zod" if options.ground_rule == "reference" else "default"),
                  labels=reader.labels())
    return write_log(log, out_path, trust_poses=trust_poses, on_frame=on_frame)
