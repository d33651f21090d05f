"""One raw AV2 log → one HDF5 file (arrays per sweep, labels per consecutive pair).

A gap in the sweeps (an interval over 1.5 × the median) splits the log into segments
(:mod:`deltaflow.data.checks`): the last sweep before a gap gets no labels, like the last sweep of
the log, and the file records each segment's first timestamp (``schema.ATTR_SEGMENT_STARTS``).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import pyarrow.feather as feather

import deltaflow
from deltaflow.data import schema
from deltaflow.data.av2.flow import GTOptions, compute_flow_labels
from deltaflow.data.av2.log import AV2Log, AV2LogError
from deltaflow.data.av2.official_f32 import city_SE3_ego_f32, ego1_SE3_ego0_f32, transform_points_f32
from deltaflow.data.h5io import LogWriter, segment_starts_attr
from deltaflow.data.pose_check import pair_positions, verify_poses
from deltaflow.geometry import relative_pose, transform_points

logger = logging.getLogger(__name__)

NOMINAL_FRAME_RATE_HZ = 10.0  # AV2 sensor logs are 10 Hz (sweeps ≈100 ms apart)


class ConvertResult(NamedTuple):
    frames: int
    points: int
    segments: int  # 1 unless gaps in the sweeps split the log


def file_attrs(log: AV2Log, options: GTOptions, frame_rate_hz: float, with_eval_mask: bool) -> dict:
    stamps = log.lidar_timestamps
    return {
        schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION,
        schema.ATTR_FRAME: "ego",
        schema.ATTR_UNITS: "m",
        schema.ATTR_FRAME_RATE: float(frame_rate_hz),
        schema.ATTR_SOURCE: f"argoverse2-sensor:{log.log_id}",
        schema.ATTR_GT_OPTIONS: options.model_dump_json(),
        schema.ATTR_SOURCE_NUM_SWEEPS: len(stamps),
        schema.ATTR_MEASURED_INTERVAL_S: float(np.median(np.diff(stamps)) / 1e9) if len(stamps) > 1 else 0.0,
        schema.ATTR_HAS_EVAL_MASK: bool(with_eval_mask),
        schema.ATTR_SEGMENT_STARTS: segment_starts_attr([stamps[i] for i in log.timing.starts]),
        "deltaflow_version": deltaflow.__version__,
    }


def read_eval_mask(masks_dir: Path, log_id: str, timestamp_ns: int, num_points: int) -> np.ndarray | None:
    """Official val/test mask file ``<masks_dir>/<log_id>/<timestamp_ns>.feather`` (column ``mask``)."""
    path = masks_dir / log_id / f"{timestamp_ns}.feather"
    if not path.is_file():
        return None
    table = feather.read_table(path)
    if "mask" not in table.column_names:
        raise AV2LogError(f"log {log_id}: eval mask {path} lacks column 'mask'")
    mask = table.column("mask").to_numpy(zero_copy_only=False).astype(bool)
    if len(mask) != num_points:
        raise AV2LogError(f"log {log_id}: eval mask {path} has {len(mask)} rows for a sweep of {num_points} points")
    return mask


def ground_mask(log: AV2Log, ground_map, points_ego: np.ndarray, timestamp_ns: int, options: GTOptions) -> np.ndarray:
    q, t = log.pose_qt(timestamp_ns)
    if options.arithmetic == "official":
        points_city = transform_points_f32(city_SE3_ego_f32(q, t), points_ego)
    else:
        points_city = transform_points(log.city_SE3_ego(timestamp_ns), points_ego.astype(np.float64))
    return ground_map.ground_mask(points_city, options.ground_threshold_m)


def convert_log(
    log_dir: str | Path,
    out_path: str | Path,
    options: GTOptions | None = None,
    eval_masks_dir: str | Path | None = None,
    frame_rate_hz: float = NOMINAL_FRAME_RATE_HZ,
    on_frame: Callable[[], None] | None = None,
    compression: str | None = None,
    trust_poses: bool = False,
) -> ConvertResult:
    """Write ``out_path`` for one log. Raises AV2LogError (nothing written), also for poses that do not fit
    the sweeps (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    options = options or GTOptions()
    log = AV2Log(log_dir, allow_missing_annotations=options.allow_missing_annotations)
    stamps = log.lidar_timestamps
    if len(stamps) < 2:
        raise AV2LogError(
            f"log {log.log_id}: a single sweep ({log.lidar_path(stamps[0])}) gives no flow pair; "
            f"a log needs at least two sweeps"
        )
    masks_dir = None if eval_masks_dir is None else Path(eval_masks_dir)
    # Validate every input before writing anything.
    timing = log.timing
    log.check_poses()
    pairs = pair_positions(len(stamps), timing.has_successor)
    verify_poses(lambda i: log.read_sweep(stamps[i]).points_ego, np.stack([log.city_SE3_ego(t) for t in stamps]),
                 pairs, names=stamps, where=f"log {log.log_id}", trust=trust_poses, error=AV2LogError)
    ground_map = log.ground_map()
    tracks = {u: i + 1 for i, u in enumerate(log.track_uuids)}

    attrs = file_attrs(log, options, frame_rate_hz, masks_dir is not None)
    measured = attrs[schema.ATTR_MEASURED_INTERVAL_S]
    if abs(measured * frame_rate_hz - 1.0) > 0.2:
        logger.warning("log %s: sweeps are %.4f s apart but the nominal frame rate is %.2f Hz (pass frame_rate_hz)",
                       log.log_id, measured, frame_rate_hz)
    frames = points = 0
    with LogWriter(out_path, attrs, compression=compression) as writer:
        sweep = log.read_sweep(stamps[0])
        for i, ts in enumerate(stamps):
            nxt = log.read_sweep(stamps[i + 1]) if i + 1 < len(stamps) else None
            pose = log.city_SE3_ego(ts)
            arrays = {
                schema.LIDAR: sweep.points_ego,
                schema.GROUND_MASK: ground_mask(log, ground_map, sweep.points_ego, ts, options),
                schema.POSE: pose,
                # laser_number 0-31 = up lidar (id 0), 32-63 = down lidar (id 1)
                schema.LIDAR_ID: (sweep.laser_number >= 32).astype(np.uint8),
                schema.LIDAR_DT: (sweep.offset_ns.astype(np.float64) / 1e9).astype(np.float32),
            }
            if nxt is not None and timing.has_successor(i):  # never a pair across a gap
                pose1 = log.city_SE3_ego(nxt.timestamp_ns)
                if options.arithmetic == "official":
                    T_labels = ego1_SE3_ego0_f32(*log.pose_qt(ts), *log.pose_qt(nxt.timestamp_ns))
                else:
                    T_labels = relative_pose(pose1, pose)
                labels = compute_flow_labels(
                    sweep.points_ego, log.cuboids(ts), log.cuboids(nxt.timestamp_ns), T_labels, tracks, options,
                    city_SE3_ego0=pose, city_SE3_ego1=pose1,
                )
                arrays.update({
                    schema.FLOW: labels.flow_total,
                    schema.FLOW_IS_VALID: labels.is_valid,
                    schema.FLOW_CATEGORY: labels.category,
                    schema.FLOW_INSTANCE: labels.instance,
                    schema.EGO_MOTION: relative_pose(pose1, pose),  # float64 ego1_SE3_ego0
                })
            if masks_dir is not None:
                mask = read_eval_mask(masks_dir, log.log_id, ts, len(sweep.points_ego))
                if mask is not None:
                    arrays[schema.EVAL_MASK] = mask
            writer.add_frame(ts, arrays)
            frames += 1
            points += len(sweep.points_ego)
            if on_frame is not None:
                on_frame()
            sweep = nxt
    return ConvertResult(frames, points, timing.num_segments)
