"""A simulated (or any preprocessed) log written as a ROS 2 bag, as a robot would record it: one
``sensor_msgs/PointCloud2`` per sweep (x, y, z float32, intensity 0, frame ``base_link``) and, when
asked, ``nav_msgs/Odometry`` of base_link in ``odom`` at every sweep stamp (``rosbags``' writer)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from deltaflow.atomic_write import OutputError, temp_path_for
from deltaflow.data import schema
from deltaflow.data.h5io import open_log

LIDAR_TOPIC = "/points"
ODOM_TOPIC = "/odom"


def bag_writer(path: str | Path):
    """rosbags' ROS 2 writer (format version 9). rosbags < 0.10 — what ouster-sdk pins beside our rosbag
    extra — has no ``version`` argument and writes its one format."""
    from rosbags.rosbag2 import Writer

    try:
        return Writer(Path(path), version=9)
    except TypeError:
        return Writer(Path(path))


def write_log_as_bag(log_path: str | Path, bag_path: str | Path, odometry: bool = True) -> int:
    """Write the sweeps of an HDF5 log (points in the base frame, poses base → world) to a ROS 2 bag
    folder; returns the number of scans."""
    bag_path = Path(bag_path)
    if bag_path.exists():
        raise OutputError(f"cannot write {bag_path}: it exists; remove it or give another name")
    # Written inside a hidden folder beside it, under its own name (a ROS 2 bag names its files after its
    # folder), then moved into place: a killed run leaves no bag that looks complete.
    staging = temp_path_for(bag_path)
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        n_scans = _write_bag(log_path, staging / bag_path.name, odometry)
        os.replace(staging / bag_path.name, bag_path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return n_scans


def _write_bag(log_path, bag_path: Path, odometry: bool) -> int:
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial.transform import Rotation

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(stamp: int, frame: str):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000,
                                                                                nanosec=stamp % 1_000_000_000),
                                        frame_id=frame)

    zero3 = lambda: T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)  # noqa: E731
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
              for i, n in enumerate(("x", "y", "z", "intensity"))]
    n_scans = 0
    with open_log(log_path) as log, bag_writer(bag_path) as w:
        c_pts = w.add_connection(LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=ts)
        c_odo = w.add_connection(ODOM_TOPIC, "nav_msgs/msg/Odometry", typestore=ts) if odometry else None
        for stamp in log.timestamps:
            stamp = int(stamp)
            pts = log.read(stamp, schema.LIDAR).astype(np.float32)
            rec = np.zeros((len(pts), 4), np.float32)
            rec[:, :3] = pts
            msg = T["sensor_msgs/msg/PointCloud2"](header=header(stamp, "base_link"), height=1, width=len(pts),
                                                   fields=fields, is_bigendian=False, point_step=16,
                                                   row_step=16 * len(pts), data=np.frombuffer(rec.tobytes(), np.uint8),
                                                   is_dense=True)
            w.write(c_pts, stamp, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
            if odometry:
                pose = log.read(stamp, schema.POSE).astype(np.float64)
                x, y, z, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()   # scalar last
                odo = T["nav_msgs/msg/Odometry"](
                    header=header(stamp, "odom"), child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](
                        pose=T["geometry_msgs/msg/Pose"](
                            position=T["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                            orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=qw)),
                        covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](linear=zero3(), angular=zero3()), covariance=np.zeros(36)))
                w.write(c_odo, stamp, ts.serialize_cdr(odo, "nav_msgs/msg/Odometry"))
            n_scans += 1
    return n_scans
