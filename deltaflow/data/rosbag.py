"""ROS 1 and ROS 2 bags → one HDF5 log, without a ROS install (``rosbags``, ``pip install rosbags``).

* Scans: ``sensor_msgs/PointCloud2`` of any field layout (x, y, z as float32 or float64 at any offset,
  other fields ignored), little- or big-endian; NaN/Inf rows (``is_dense`` false) are dropped and
  counted. One group per scan, keyed by its header stamp in nanoseconds.
* Frames: points are moved from the cloud's ``frame_id`` into the base frame with the sensor→base
  extrinsic from ``/tf_static`` when it has one (else the cloud frame is the base frame, and the
  summary says so); ``pose`` is base→world.
* Poses: ``nav_msgs/Odometry`` (``--pose-topic``), a ``/tf`` edge (``--tf world:base_link``), or KISS-ICP
  odometry over the scans (``--odometry kiss-icp``); poses are interpolated to each scan's stamp
  (translation linearly, rotation by slerp); a scan outside the poses' time span is an error.
* Checks as for every reader (deltaflow/data/checks.py): strictly increasing stamps, gaps split the log
  into segments, implausible coordinates are errors; a bag that fails leaves no output.
* Memory stays one scan: a first pass reads stamps, frames and poses; the scans are read again for
  odometry (if asked) and for the one writer (:mod:`deltaflow.data.ingest.writer`: ground, ego motion,
  the poses check on the scans it keeps, before the file is committed).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deltaflow.data.checks import MAX_NAN_SHARE, check_coordinates, sweep_timing
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ingest.attrs import FitGroundOptions, LogAttrs
from deltaflow.data.ingest.frames import TIME_UNITS, Frame, LogPlan
from deltaflow.data.ingest.writer import replacing, write_log
from deltaflow.geometry import interpolate_rigid, quat_to_rotation, se3_from_rt

logger = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
# PointField datatypes → numpy (sensor_msgs/PointField constants 1..8)
_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


class BagDataError(ValueError):
    """A bag that cannot give a log; the message names the bag, the topic, the scan and the field."""


def _reader(bag: Path):
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise BagDataError(f"{bag}: reading bags needs rosbags: pip install rosbags (or 'deltaflow[rosbag]')") from None
    if not bag.exists():
        raise FileNotFoundError(f"{bag}: no such bag (a ROS 1 .bag file, or a ROS 2 bag folder / .mcap)")
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def list_topics(bag: str | Path) -> list[tuple[str, str, int]]:
    """(topic, message type, messages) of every topic of the bag."""
    bag = Path(bag)
    try:
        with _reader(bag) as r:
            return sorted((c.topic, c.msgtype, c.msgcount) for c in r.connections)
    except (OSError, ValueError) as err:
        if isinstance(err, (BagDataError, FileNotFoundError)):
            raise
        raise BagDataError(f"{bag}: not a readable ROS bag ({err})") from None


def cloud_xyz(msg, where: str) -> tuple[np.ndarray, int]:
    """(finite x, y, z float32 of a PointCloud2, rows dropped for NaN/Inf)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise BagDataError(f"{where}: PointCloud2 has no field {', '.join(missing)} (fields: {', '.join(fields)})")
    order = ">" if msg.is_bigendian else "<"
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(), np.uint8)
    if msg.height > 1 and int(msg.row_step) != msg.width * step:   # padded rows: keep each row's points
        data = data.reshape(int(msg.height), int(msg.row_step))[:, :msg.width * step].reshape(-1)
    if data.size < n * step:
        raise BagDataError(f"{where}: data holds {data.size} bytes, {n} points × point_step {step} need {n * step}")
    cols = []
    for name in "xyz":
        f = fields[name]
        if f.datatype not in (7, 8):
            raise BagDataError(f"{where}: field {name} has datatype {f.datatype}; x, y, z must be float32 (7) or float64 (8)")
        dt = np.dtype(order + _FIELD_DTYPES[f.datatype])
        cols.append(np.ndarray((n,), dtype=dt, buffer=data, offset=int(f.offset), strides=(step,)).astype(np.float64))
    xyz = np.stack(cols, axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    if n == 0 or finite.sum() <= (1 - MAX_NAN_SHARE) * n:   # organised clouds have NaN rows, not nearly all
        raise BagDataError(f"{where}: {n - int(finite.sum()):,} of {n:,} points have NaN/Inf in x, y or z"
                           + (": an empty scan" if n == 0 else " (more than 90 %): a broken or blinded scan"))
    xyz = xyz[finite]
    check_coordinates(xyz, where, error=BagDataError)
    return xyz, int((~finite).sum())


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _rigid(q, t, where: str) -> np.ndarray:
    values = [q.w, q.x, q.y, q.z, t.x, t.y, t.z]
    if not np.isfinite(values).all():
        raise BagDataError(f"{where}: pose has NaN/Inf (position {t.x}, {t.y}, {t.z}; orientation w {q.w}, x {q.x}, "
                           f"y {q.y}, z {q.z})")
    return se3_from_rt(quat_to_rotation(q.w, q.x, q.y, q.z), [t.x, t.y, t.z])


def _transform(tf, where: str = "transform") -> np.ndarray:
    return _rigid(tf.rotation, tf.translation, where)


def _pose_of(pose, where: str = "pose") -> np.ndarray:
    return _rigid(pose.orientation, pose.position, where)


@dataclass
class PoseTrack:
    stamps: np.ndarray   # (K,) int64 ns, increasing
    poses: np.ndarray    # (K, 4, 4)

    def at(self, stamp: int, where: str) -> np.ndarray:
        """The pose at ``stamp``: translation interpolated linearly, rotation by slerp."""
        s = self.stamps
        if stamp < s[0] or stamp > s[-1]:
            raise BagDataError(f"{where}: stamp {stamp} is outside the poses' time span ({s[0]} … {s[-1]}): no pose "
                               f"to interpolate")
        j = int(np.searchsorted(s, stamp))
        if s[j] == stamp:
            return self.poses[j].copy()
        a, b = j - 1, j
        return interpolate_rigid(self.poses[a], self.poses[b], (stamp - s[a]) / (s[b] - s[a]))


def _track(stamps, poses, where: str) -> PoseTrack:
    if not stamps:
        raise BagDataError(f"{where}: no poses")
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    s = np.asarray(stamps, dtype=np.int64)[order]
    p = np.stack(poses)[order]
    keep = np.concatenate([[True], np.diff(s) > 0])   # one pose per stamp (the first)
    return PoseTrack(s[keep], p[keep])


@dataclass
class BagScans:
    """What one pass over a bag finds out about its scans, before any scan is kept in memory."""

    bag: Path
    topic: str
    stamps: list[int]                 # header stamps of the scans, in bag order
    extrinsic: np.ndarray | None      # cloud frame → base frame (/tf_static), or None: the cloud frame is the base
    track: PoseTrack | None           # poses from --pose-topic or --tf
    notes: list[str]

    def __iter__(self):
        """(stamp, base-frame xyz float64, NaN rows dropped) of each scan, read from the bag again: memory
        stays one scan, however long the recording."""
        with _reader(self.bag) as r:
            for conn, _, raw in r.messages(connections=[c for c in r.connections if c.topic == self.topic]):
                msg = r.deserialize(raw, conn.msgtype)
                stamp = _stamp_ns(msg.header)
                xyz, dropped = cloud_xyz(msg, f"{self.bag} {self.topic} scan {stamp}")
                if self.extrinsic is not None:
                    xyz = xyz @ self.extrinsic[:3, :3].T + self.extrinsic[:3, 3]
                yield stamp, xyz, dropped


def read_bag(bag: str | Path, lidar_topic: str, pose_topic: str | None = None, tf_edge: str | None = None,
             base_frame: str | None = None) -> BagScans:
    """One pass over the bag: the scans' stamps and frame, the /tf_static extrinsic and the poses. The
    scans themselves are read by iterating over the result."""
    bag = Path(bag)
    notes: list[str] = []
    with _reader(bag) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        if lidar_topic not in topics:
            clouds = [t for t, m in topics.items() if m == POINTCLOUD2]
            raise BagDataError(f"{bag}: no topic {lidar_topic!r}; PointCloud2 topics: {', '.join(clouds) or 'none'} "
                               f"(--list-topics shows all)")
        if topics[lidar_topic] != POINTCLOUD2:
            raise BagDataError(f"{bag}: topic {lidar_topic} is {topics[lidar_topic]}, not {POINTCLOUD2}")
        if pose_topic is not None and topics.get(pose_topic) != ODOMETRY:
            raise BagDataError(f"{bag}: pose topic {pose_topic!r} is {topics.get(pose_topic, 'missing')}, not {ODOMETRY}")
        world = child = None
        if tf_edge is not None:
            if tf_edge.count(":") != 1:
                raise BagDataError(f"--tf {tf_edge!r}: give PARENT:CHILD, e.g. world:base_link")
            world, child = tf_edge.split(":")
            if "/tf" not in topics:
                raise BagDataError(f"{bag}: --tf {tf_edge} needs a /tf topic, and the bag has none")
        statics: dict[tuple[str, str], np.ndarray] = {}
        pose_stamps, track_poses, scan_stamps = [], [], []
        cloud_frame = None
        wanted = [c for c in r.connections if c.topic in {lidar_topic, pose_topic, "/tf", "/tf_static"}]
        for conn, _, raw in r.messages(connections=wanted):
            msg = r.deserialize(raw, conn.msgtype)
            if conn.topic == "/tf_static":
                for t in msg.transforms:
                    statics[t.header.frame_id, t.child_frame_id] = _transform(
                        t.transform, f"{bag} /tf_static {t.header.frame_id} → {t.child_frame_id}")
            elif conn.topic == pose_topic:
                pose_stamps.append(_stamp_ns(msg.header))
                track_poses.append(_pose_of(msg.pose.pose, f"{bag} {pose_topic} message {len(pose_stamps) - 1} "
                                                           f"(stamp {pose_stamps[-1]})"))
                base_frame = base_frame or msg.child_frame_id
            elif conn.topic == "/tf" and tf_edge is not None:
                for t in msg.transforms:
                    if t.header.frame_id == world and t.child_frame_id == child:
                        pose_stamps.append(_stamp_ns(t.header))
                        track_poses.append(_transform(t.transform, f"{bag} /tf {world} → {child} at {pose_stamps[-1]}"))
            elif conn.topic == lidar_topic:
                scan_stamps.append(_stamp_ns(msg.header))
                cloud_frame = msg.header.frame_id
    if not scan_stamps:
        raise BagDataError(f"{bag}: topic {lidar_topic} has no messages")
    base_frame = base_frame or child
    extrinsic = statics.get((base_frame, cloud_frame)) if base_frame else None
    if extrinsic is not None:
        notes.append(f"points moved from {cloud_frame} to {base_frame} with /tf_static")
    else:
        notes.append(f"no /tf_static {base_frame or '?'} → {cloud_frame}: the cloud frame {cloud_frame!r} is the base frame")
    track = None
    if pose_topic is not None or tf_edge is not None:
        source = pose_topic or f"/tf {tf_edge}"
        track = _track(pose_stamps, track_poses, f"{bag} {source}")
        notes.append(f"poses from {source} ({len(track.stamps)} poses), interpolated to the scan stamps")
    return BagScans(bag, lidar_topic, scan_stamps, extrinsic, track, notes)


def preprocess_rosbag(bag: str | Path, out_path: str | Path, lidar_topic: str, pose_topic: str | None = None,
                      tf_edge: str | None = None, odometry: str | None = None, odometry_max_range_m: float = 100.0,
                      ground: str = "auto", ground_threshold_m: float = 0.3, progress: bool = True,
                      seed: int = 0, trust_poses: bool = False) -> dict:
    """Write one HDF5 log of the bag's scans; returns a summary. Exactly one pose source is needed. Poses
    that do not fit the scans (a wrong extrinsic, the odometry of another frame: :mod:`deltaflow.data.pose_check`)
    are an error unless ``trust_poses``."""
    bag, out_path = Path(bag), Path(out_path)
    sources = [s for s in (pose_topic, tf_edge, odometry) if s is not None]
    if len(sources) != 1:
        raise BagDataError(f"{bag}: give exactly one pose source: --pose-topic TOPIC (nav_msgs/Odometry), "
                           f"--tf PARENT:CHILD or --odometry kiss-icp" + (f" (got {', '.join(sources)})" if sources else ""))
    if odometry not in (None, "kiss-icp"):
        raise BagDataError(f"odometry must be 'kiss-icp', got {odometry!r}")
    ground = resolve_ground_method(ground)
    t0 = time.perf_counter()
    with replacing(out_path):   # an earlier result is no longer what the bag gives
        scans = read_bag(bag, lidar_topic, pose_topic, tf_edge)
        stamps, notes = scans.stamps, scans.notes
        where = f"{bag} {lidar_topic}"
        timing = sweep_timing(stamps, lambda i: str(stamps[i]), TIME_UNITS["ns"][0], where, BagDataError)
        trajectory = None
        if odometry is not None:   # a pass over the scans of its own: memory stays one scan
            from deltaflow.data.odometry import odometry_poses, trajectory_summary

            poses = odometry_poses((xyz for _, xyz, _ in scans), odometry_max_range_m, str(bag))
            trajectory = trajectory_summary(poses)
            notes.append(f"poses from KISS-ICP (max range {odometry_max_range_m:g} m)")
        else:
            poses = np.stack([scans.track.at(s, f"{bag} {lidar_topic} scan {s}") for s in stamps])

        def frames():
            for i, (_, xyz, nan_rows) in enumerate(scans):
                yield Frame(xyz.astype(np.float32), poses[i], dropped=nan_rows)

        attrs = LogAttrs(source=f"rosbag:{bag.name}:{lidar_topic}", source_num_sweeps=len(stamps),
                         record_interval=False, pose_source=notes[-1],
                         gt_options=FitGroundOptions(ground=ground, ground_threshold_m=ground_threshold_m).model_dump_json())
        plan = LogPlan(where=where, error=BagDataError, stamps=stamps, keys=stamps, names=[str(s) for s in stamps],
                       time_unit="ns", attrs=attrs, frames=frames, ground=GroundFit(ground, ground_threshold_m, seed),
                       timing=timing, desc="scans")
        result = write_log(plan, out_path, trust_poses=trust_poses, progress=progress)
    notes.append(result.pose_check)
    if result.nan_points_dropped:
        logger.warning("%s: dropped %d NaN/Inf points of %s", bag, result.nan_points_dropped, lidar_topic)
    result.seconds = time.perf_counter() - t0
    return result.summary(scans=result.frames, notes=notes, odometry=trajectory)
