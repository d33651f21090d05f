"""One raw AV2 log → one HDF5 file (arrays per sweep, labels per consecutive pair): the AV2 reader's own
parsing, map ground and label rule; the shared steps are :mod:`deltaflow.data.ingest.writer`'s.

A gap in the sweeps (an interval over 1.5 × the median) splits the log into segments
(:mod:`deltaflow.data.checks`): the last sweep before a gap gets no labels, like the last sweep of
the log, and the file records each segment's first timestamp (``schema.ATTR_SEGMENT_STARTS``).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow.feather as feather

import deltaflow
from deltaflow.data import schema
from deltaflow.data.av2.flow import GTOptions, compute_flow_labels
from deltaflow.data.av2.log import AV2Log, AV2LogError
from deltaflow.data.av2.official_f32 import city_SE3_ego_f32, ego1_SE3_ego0_f32, transform_points_f32
from deltaflow.data.ground import GroundFit
from deltaflow.data.ingest.attrs import LogAttrs
from deltaflow.data.ingest.frames import Frame, LogPlan
from deltaflow.data.ingest.writer import LogResult, write_log
from deltaflow.geometry import transform_points

logger = logging.getLogger(__name__)

NOMINAL_FRAME_RATE_HZ = 10.0  # AV2 sensor logs are 10 Hz (sweeps ≈100 ms apart)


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


def map_ground_mask(log: AV2Log, ground_map, points_ego: np.ndarray, timestamp_ns: int, options: GTOptions) -> np.ndarray:
    """The map raster's ground, the points moved to the city frame in the official loader's arithmetic."""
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
) -> LogResult:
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
    timing = log.timing          # validate every input before writing anything
    log.check_poses()
    poses = np.stack([log.city_SE3_ego(t) for t in stamps])
    ground_map = log.ground_map()
    tracks = {u: i + 1 for i, u in enumerate(log.track_uuids)}
    measured = timing.nominal_interval / 1e9
    if abs(measured * frame_rate_hz - 1.0) > 0.2:
        logger.warning("log %s: sweeps are %.4f s apart but the nominal frame rate is %.2f Hz (pass frame_rate_hz)",
                       log.log_id, measured, frame_rate_hz)

    def frames():
        for i, ts in enumerate(stamps):
            sweep = log.read_sweep(ts)
            arrays = {
                # laser_number 0-31 = up lidar (id 0), 32-63 = down lidar (id 1)
                schema.LIDAR_ID: (sweep.laser_number >= 32).astype(np.uint8),
                schema.LIDAR_DT: (sweep.offset_ns.astype(np.float64) / 1e9).astype(np.float32),
            }
            if masks_dir is not None:
                mask = read_eval_mask(masks_dir, log.log_id, ts, len(sweep.points_ego))
                if mask is not None:
                    arrays[schema.EVAL_MASK] = mask
            yield Frame(sweep.points_ego, poses[i], arrays, data=ts,
                        ground=map_ground_mask(log, ground_map, sweep.points_ego, ts, options))

    def labels(cur: Frame, nxt: Frame, arrays: dict) -> dict:
        ts, ts1 = cur.data, nxt.data
        if options.arithmetic == "official":
            T_labels = ego1_SE3_ego0_f32(*log.pose_qt(ts), *log.pose_qt(ts1))
        else:
            T_labels = arrays[schema.EGO_MOTION]
        labels = compute_flow_labels(cur.points, log.cuboids(ts), log.cuboids(ts1), T_labels, tracks, options,
                                     city_SE3_ego0=cur.pose, city_SE3_ego1=nxt.pose)
        return {schema.FLOW: labels.flow_total, schema.FLOW_IS_VALID: labels.is_valid,
                schema.FLOW_CATEGORY: labels.category, schema.FLOW_INSTANCE: labels.instance}

    extra = {"deltaflow_version": deltaflow.__version__}
    up_lidar = log.ego_SE3_sensor("up_lidar") if log.has_sensor("up_lidar") else None
    if up_lidar is not None:
        extra[schema.ATTR_SENSOR_ORIGIN] = up_lidar[:3, 3].astype(np.float64)
    attrs = LogAttrs(source=f"argoverse2-sensor:{log.log_id}", gt_options=options.model_dump_json(),
                     source_num_sweeps=len(stamps), frame_rate_hz=float(frame_rate_hz),
                     has_eval_mask=masks_dir is not None, extra=extra)
    plan = LogPlan(where=f"log {log.log_id}", error=AV2LogError, stamps=stamps, keys=stamps, names=stamps,
                   time_unit="ns", attrs=attrs, frames=frames, ground=GroundFit("none"), labels=labels,
                   check_points=lambda i: log.read_sweep(stamps[i]).points_ego, poses=poses, timing=timing)
    return write_log(plan, out_path, trust_poses=trust_poses, compression=compression, on_frame=on_frame)
