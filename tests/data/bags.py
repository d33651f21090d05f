"""Small ROS 2 bags for the rosbag reader's tests, written with rosbags' own writer: a static room seen by
a LiDAR mounted on a base that drives +0.3 m per scan, with odometry, /tf and /tf_static."""
from __future__ import annotations

import numpy as np

from deltaflow.geometry import se3_from_rt

MOUNT = se3_from_rt(np.eye(3), [0.5, 0.0, 1.8])   # lidar → base_link (sensor 1.8 m up, 0.5 m forward)
STEP_NS = 100_000_000
T0 = 1_700_000_000_000_000_000


def room(rng):
    return np.concatenate([
        np.c_[rng.uniform(-8, 8, 3000), np.full(3000, 6.0), rng.uniform(0, 3, 3000)],
        np.c_[np.full(3000, 9.0), rng.uniform(-6, 6, 3000), rng.uniform(0, 3, 3000)],
        np.c_[rng.uniform(-8, 8, 3000), np.full(3000, -5.0), rng.uniform(0, 3, 3000)],
        np.c_[rng.uniform(-8, 8, 2500), rng.uniform(-5, 6, 2500), np.zeros(2500)],
        np.c_[np.full(2500, -7.0), rng.uniform(-5, 6, 2500), rng.uniform(0, 3, 2500)],
        rng.uniform([-6, -4, 0], [6, 5, 2], (300, 3)),
    ])


def base_pose(i: int) -> np.ndarray:
    return se3_from_rt(np.eye(3), [0.3 * i, 0.0, 0.0])


def write_bag(path, scans: int = 5, float64: bool = False, extra_field: bool = True, nan_rows: int = 0,
              odometry: bool = True, tf: bool = True, tf_static: bool = True, drop: tuple = (), seed: int = 0,
              mount: np.ndarray = MOUNT, static_mount: np.ndarray | None = None, nan_pose_at: int | None = None):
    """Returns (world points, base poses by stamp). ``mount``: the LiDAR's true lidar → base transform;
    ``static_mount``: what /tf_static says it is (default: the truth)."""
    from rosbags.typesys import Stores, get_typestore

    from deltaflow.sim.rosbag_writer import bag_writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(seed)
    world = room(rng)
    header = lambda stamp, frame: T["std_msgs/msg/Header"](  # noqa: E731
        stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000), frame_id=frame)

    def transform(M):
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
        return T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                                               rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    poses = {}
    with bag_writer(path) as w:
        c_pts = w.add_connection("/points", T["sensor_msgs/msg/PointCloud2"].__msgtype__, typestore=ts)
        c_odo = w.add_connection("/odom", T["nav_msgs/msg/Odometry"].__msgtype__, typestore=ts) if odometry else None
        c_tf = w.add_connection("/tf", T["tf2_msgs/msg/TFMessage"].__msgtype__, typestore=ts) if tf else None
        c_st = w.add_connection("/tf_static", T["tf2_msgs/msg/TFMessage"].__msgtype__, typestore=ts) if tf_static else None
        if tf_static:
            st = T["geometry_msgs/msg/TransformStamped"](header=header(T0, "base_link"), child_frame_id="lidar",
                                                         transform=transform(mount if static_mount is None
                                                                             else static_mount))
            w.write(c_st, T0, ts.serialize_cdr(T["tf2_msgs/msg/TFMessage"](transforms=[st]), "tf2_msgs/msg/TFMessage"))
        for i in range(scans + 1):   # odometry/tf one step beyond the last scan: every scan is interpolated
            stamp = T0 + i * STEP_NS
            pose = base_pose(i)
            if i == nan_pose_at:
                pose = pose.copy()
                pose[1, 3] = np.nan
            if odometry:
                odo = T["nav_msgs/msg/Odometry"](
                    header=header(stamp, "odom"), child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](
                        pose=T["geometry_msgs/msg/Pose"](
                            position=T["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
                        covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                                           angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                        covariance=np.zeros(36)))
                w.write(c_odo, stamp, ts.serialize_cdr(odo, "nav_msgs/msg/Odometry"))
            if tf:
                t = T["geometry_msgs/msg/TransformStamped"](header=header(stamp, "world"), child_frame_id="base_link",
                                                            transform=transform(pose))
                w.write(c_tf, stamp, ts.serialize_cdr(T["tf2_msgs/msg/TFMessage"](transforms=[t]), "tf2_msgs/msg/TFMessage"))
            if i >= scans or i in drop:
                continue
            # the scan: world points in the lidar frame, taken half-way between two odometry stamps
            stamp_scan = stamp + STEP_NS // 2
            pose_scan = base_pose(i + 0.5) @ mount
            local = (world - pose_scan[:3, 3]) @ pose_scan[:3, :3]
            local = local + rng.normal(0, 0.003, local.shape)
            dt = np.float64 if float64 else np.float32
            names = ["x", "y", "z"] + (["intensity", "ring"] if extra_field else [])
            rec = np.zeros(len(local), dtype=[("x", dt), ("y", dt), ("z", dt)] +
                           ([("intensity", np.float32), ("ring", np.uint16)] if extra_field else []))
            rec["x"], rec["y"], rec["z"] = local[:, 0], local[:, 1], local[:, 2]
            if nan_rows:
                rec["x"][:nan_rows] = np.nan
            fields = [T["sensor_msgs/msg/PointField"](name=n, offset=rec.dtype.fields[n][1],
                                                      datatype={np.dtype(np.float32): 7, np.dtype(np.float64): 8,
                                                                np.dtype(np.uint16): 4}[rec.dtype.fields[n][0]], count=1)
                      for n in names]
            data = np.frombuffer(rec.tobytes(), np.uint8)
            msg = T["sensor_msgs/msg/PointCloud2"](header=header(stamp_scan, "lidar"), height=1, width=len(rec),
                                                   fields=fields, is_bigendian=False, point_step=rec.dtype.itemsize,
                                                   row_step=rec.dtype.itemsize * len(rec), data=data,
                                                   is_dense=nan_rows == 0)
            w.write(c_pts, stamp_scan, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
            poses[stamp_scan] = base_pose(i + 0.5)
    return world, poses
