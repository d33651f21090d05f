"""Simulated streets written as a ZOD Sequences dataroot (what ``zod.ZodSequences`` loads).

    <root>/trainval-sequences-<version>.json          {"train": [info, …], "val": [info, …]}
    <root>/sequences/<id>/info.json                   the same info record
    <root>/sequences/<id>/{calibration.json, ego_motion.json, oxts.hdf5, metadata.json}
    <root>/sequences/<id>/annotations/object_detection.json      the keyframe's boxes
    <root>/sequences/<id>/lidar_velodyne/<id>_sim_<ISO time>.npy  one scan per 100 ms

The rig: a VLS-128-like unit (32 of its beams here, diodes 0-31, −25° … +15°, 2.1 m up, slightly
yawed and pitched) and the two 16-beam short-range units (diodes 128-143, 144-159) on the front
corners, all in the VLS-128's frame in one scan file, as ZOD stores them. Scans are instantaneous (ZOD's
are pointwise compensated); each point's ``timestamp`` is its firing time in µs around the core time in
the file name. The ego motion is sampled at 100 Hz (as the oxts). The front camera runs at 40 Hz,
12 ms after each scan's core time and every 25 ms after, so the reference's every-4th camera frame
meets one scan per 100 ms; the info record lists these frames, but no images are written (nothing
here reads pixels). The keyframe is the camera frame nearest the middle; every agent with a return at
that scan and its box's centre in the camera's view is annotated in the LiDAR frame at the keyframe
time, with its 2D box the projected corners. Sequences are ``000000``, ``000001``, …, train and val
alternately.
"""
from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone
from pathlib import Path

import h5py
import numpy as np

from deltaflow.atomic_write import write_bytes, write_text
from deltaflow.data.nuscenes.tables import sensor_to_ego
from deltaflow.geometry import inverse_se3, se3_from_rt, transform_points
from deltaflow.sim.config import LidarConfig, LidarUnitConfig, SimConfig
from deltaflow.sim.lidar import LidarUnit, cast_sweep, fire_offsets_s
from deltaflow.sim.nuscenes_writer import TimedLog
from deltaflow.sim.scene_dataroot import scene_sim_config, scene_start_us, simulate_logs
from deltaflow.sim.scene_tables import quat_wxyz
from deltaflow.sim.streets import generate_street_scene

SCAN_INTERVAL_US = 100_000            # 10 Hz
FIRST_SCAN_US = 50_000                # after the ego motion's start: the first scan's points fire from 0
CAMERA_INTERVAL_US = 25_000           # 40 Hz
CAMERA_AFTER_SCAN_US = 12_000         # off the ego motion's 10 ms grid: the poses are interpolated
EGO_MOTION_INTERVAL_US = 10_000       # 100 Hz
VERSIONS = ("mini", "full")
_T0_US = 1_655_117_406_039_903        # a ZOD-like epoch (µs)
_OXTS_EPOCH = datetime(1980, 1, 6, tzinfo=timezone.utc)
_LEAP_SECONDS = 18.0
UNITS = (  # name, beams, elevations, first diode, azimuth step, mount (m), rpy (deg)
    ("VLS128", 32, (-25.0, 15.0), 0, 0.4, (0.9, 0.0, 2.1), (0.3, -0.5, 1.5)),
    ("VLP16_LEFT", 16, (-15.0, 15.0), 128, 1.0, (3.5, 0.85, 0.7), (0.0, 0.0, 60.0)),
    ("VLP16_RIGHT", 16, (-15.0, 15.0), 144, 1.0, (3.5, -0.85, 0.7), (0.0, 0.0, -60.0)),
)
IMAGE_WH = (3848, 2168)
INTRINSICS = np.array([[1900.0, 0.0, IMAGE_WH[0] / 2], [0.0, 1900.0, IMAGE_WH[1] / 2], [0.0, 0.0, 1.0]])
EGO_SE3_CAMERA = se3_from_rt(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.array([2.0, 0.0, 1.4]))
# Simulator categories → ZOD (class, type, with_rider)
SIM_TO_ZOD: dict[str, tuple[str, str | None, bool | None]] = {
    "REGULAR_VEHICLE": ("Vehicle", "Car", None), "LARGE_VEHICLE": ("Vehicle", "HeavyEquip", None),
    "BUS": ("Vehicle", "Bus", None), "BOX_TRUCK": ("Vehicle", "Truck", None), "PEDESTRIAN": ("Pedestrian", None, None),
    "BICYCLIST": ("VulnerableVehicle", "Bicycle", True), "MOTORCYCLIST": ("VulnerableVehicle", "Motorcycle", True),
    "WHEELED_DEVICE": ("VulnerableVehicle", "PersonalTransporter", True),
    "BICYCLE": ("VulnerableVehicle", "Bicycle", False), "BOLLARD": ("TrafficGuide", None, None),
    "CONSTRUCTION_CONE": ("TrafficGuide", None, None),
}


def zod_sim_config(base: SimConfig, azimuth_step_deg: float = 0.4) -> SimConfig:
    """``base``'s scene and noise with ZOD's three LiDARs at 10 Hz (``azimuth_step_deg``: the VLS-128's)."""
    cfg = base.model_copy(deep=True)
    units = [LidarUnitConfig(name=name, elevations_deg=np.linspace(*span, beams).round(3).tolist(),
                             azimuth_step_deg=azimuth_step_deg if first == 0 else step, first_laser_number=first,
                             translation_m=mount, rpy_deg=rpy).model_dump()
             for name, beams, span, first, step, mount, rpy in UNITS]
    cfg.lidar = LidarConfig(**{**cfg.lidar.model_dump(), "units": units, "rotation_hz": 10.0,
                               "max_range_m": min(cfg.lidar.max_range_m, 150.0)})
    return cfg


class ZodLog(TimedLog):
    """A :class:`TimedLog` whose ``points_sensor[i]`` are the scan in the VLS-128 frame (float32, as the
    file holds), with ``diodes[i]`` and ``offsets_us[i]`` per point."""

    diodes: list[np.ndarray]
    offsets_us: list[np.ndarray]


def simulate_zod_scans(config: SimConfig, num_scans: int, rng: np.random.Generator, log_id: str,
                       on_sweep=None) -> ZodLog:
    """A new street ray-cast every 100 ms by ZOD's three LiDARs, points rounded through the files'
    float32 VLS-128 frame, so ``sweeps[i].points_ego`` is what a reader of the scan files gets."""
    if num_scans < 2:
        raise ValueError(f"a ZOD sequence needs ≥ 2 scans, got {num_scans}")
    scene = generate_street_scene(config.scene, num_scans + 1, rng)      # one more: the ego motion runs on
    units = [LidarUnit.from_config(u) for u in config.lidar.units]
    lidar_SE3_ego = inverse_se3(units[0].ego_SE3_sensor)
    times = (FIRST_SCAN_US + np.arange(num_scans) * SCAN_INTERVAL_US) * 1e-6
    poses, sweeps, points, diodes, offsets = [], [], [], [], []
    for i, t_s in enumerate(times):
        ret = cast_sweep(scene, config.lidar, units, float(t_s), rng)
        p_lidar = transform_points(lidar_SE3_ego, ret.points_ego).astype(np.float32)
        ret.points_ego = sensor_to_ego(p_lidar, units[0].ego_SE3_sensor)
        azimuth = np.arctan2(p_lidar[:, 1], p_lidar[:, 0])
        offsets.append(np.round((fire_offsets_s(azimuth, 10.0) - 0.05) * 1e6).astype(np.int64))
        sweeps.append(ret)
        points.append(p_lidar)
        diodes.append(ret.laser_number.astype(np.uint8))
        poses.append(scene.city_SE3_ego(float(t_s)))
        if on_sweep is not None:
            on_sweep(i)
    log = ZodLog(log_id=log_id, scene=scene, units=units, timestamps_ns=(times * 1e9).round().astype(np.int64),
                 city_SE3_ego=np.stack(poses), sweeps=sweeps, sweep_times_s=times, points_sensor=points)
    log.diodes, log.offsets_us = diodes, offsets
    return log


def iso(t_us: int) -> str:
    """ZOD's time format, e.g. ``2022-06-13T10:50:06.039903Z``."""
    return (datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(microseconds=int(t_us))).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def scan_bytes(log: ZodLog, i: int) -> bytes:
    """Scan ``i`` as ZOD's ``.npy`` records."""
    import io

    p = log.points_sensor[i]
    rows = np.zeros(len(p), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("timestamp", "<i8"),
                                   ("intensity", "u1"), ("diode_index", "u1")])
    rows["x"], rows["y"], rows["z"] = p[:, 0], p[:, 1], p[:, 2]
    rows["timestamp"], rows["intensity"], rows["diode_index"] = log.offsets_us[i], log.sweeps[i].intensity, log.diodes[i]
    buf = io.BytesIO()
    np.save(buf, rows)
    return buf.getvalue()


def ego_motion_record(log: ZodLog, start_us: int) -> tuple[dict, np.ndarray]:
    """``ego_motion.json``'s fields at 100 Hz over the sequence, and the sample times (s from the start)."""
    end_us = int(round(log.sweep_times_s[-1] * 1e6)) + FIRST_SCAN_US
    rel = np.arange(0, end_us + 1, EGO_MOTION_INTERVAL_US)
    poses = np.stack([log.scene.city_SE3_ego(t * 1e-6) for t in rel])
    vel_world = np.gradient(poses[:, :3, 3], rel * 1e-6, axis=0)
    vel = np.einsum("nji,nj->ni", poses[:, :3, :3], vel_world)          # in the ego frame
    acc = np.gradient(vel, rel * 1e-6, axis=0)
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    rates = np.zeros_like(vel)
    rates[:, 2] = np.gradient(yaw, rel * 1e-6)
    record = {"poses": poses.tolist(), "velocities": vel.tolist(), "accelerations": acc.tolist(),
              "angular_rates": rates.tolist(), "timestamps": [(start_us + int(t)) / 1e6 for t in rel],
              "origin_lat_lon": [57.7089, 11.9746]}
    return record, rel


def write_oxts(path: Path, record: dict) -> None:
    """``oxts.hdf5``: the same motion in the oxts' fields (GPS time, velocities forward/lateral/down)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    v, a, w = (np.asarray(record[k]) for k in ("velocities", "accelerations", "angular_rates"))
    epoch = np.asarray(record["timestamps"])
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f["poses"] = np.asarray(record["poses"])
        f["timestamp"] = epoch - _OXTS_EPOCH.timestamp() - _LEAP_SECONDS
        f["leapSeconds"] = np.full(len(epoch), _LEAP_SECONDS)
        for name, col in (("velForward", v[:, 0]), ("velLateral", v[:, 1]), ("velDown", -v[:, 2]),
                          ("accelerationX", a[:, 0]), ("accelerationY", a[:, 1]), ("accelerationZ", a[:, 2]),
                          ("angularRateX", w[:, 0]), ("angularRateY", w[:, 1]), ("angularRateZ", w[:, 2])):
            f[name] = col
        f["posLat"] = np.full(len(epoch), record["origin_lat_lon"][0])
        f["posLon"] = np.full(len(epoch), record["origin_lat_lon"][1])
    tmp.replace(path)


def project(points_ego: np.ndarray) -> np.ndarray | None:
    """Pixel coordinates of ego-frame points in the front camera, None when any is behind it."""
    cam = transform_points(inverse_se3(EGO_SE3_CAMERA), points_ego)
    if (cam[:, 2] <= 0.5).any():
        return None
    uv = cam @ INTRINSICS.T
    return uv[:, :2] / uv[:, 2:3]


def object_records(log: ZodLog, scan: int, key_rel_us: int, name: str) -> list[dict]:
    """The keyframe's annotations: agents with a return in scan ``scan`` whose box is in the camera's view."""
    t_key = key_rel_us * 1e-6
    world_SE3_ego = log.scene.city_SE3_ego(t_key)
    lidar_SE3_world = inverse_se3(world_SE3_ego @ log.units[0].ego_SE3_sensor)
    counts = log.num_interior_points(scan)
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    out = []
    for a, agent in enumerate(log.scene.agents):
        if agent.category not in SIM_TO_ZOD or counts[a] == 0:
            continue
        box = lidar_SE3_world @ agent.city_SE3_object(log.scene.ground, t_key)
        lwh = agent.annotation_lwh
        uv = project(transform_points(log.units[0].ego_SE3_sensor @ box, corners * lwh))
        if uv is None or not ((0 <= uv[:, 0].mean() < IMAGE_WH[0]) and (0 <= uv[:, 1].mean() < IMAGE_WH[1])):
            continue
        uv = np.clip(uv, 0, np.array(IMAGE_WH) - 1)
        x0, y0, x1, y1 = uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()
        cls, obj_type, rider = SIM_TO_ZOD[agent.category]
        qw, qx, qy, qz = quat_wxyz(box[:3, :3])
        props = {"annotation_uuid": f"{name}-agent-{a:03d}", "class": cls, "unclear": False,
                 "location_3d": {"type": "Point", "coordinates": box[:3, 3].tolist()},
                 "size_3d_length": float(lwh[0]), "size_3d_width": float(lwh[1]), "size_3d_height": float(lwh[2]),
                 "orientation_3d_qw": qw, "orientation_3d_qx": qx, "orientation_3d_qy": qy, "orientation_3d_qz": qz,
                 "occlusion_ratio": "None"}
        if obj_type is not None:
            props["type"] = obj_type
        if rider is not None:
            props["with_rider"] = str(rider)
        out.append({"geometry": {"type": "MultiPoint",
                                 "coordinates": [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]}, "properties": props})
    return out


def write_sequence(root: Path, log: ZodLog, start_us: int) -> dict:
    """One sequence's files; returns its info record (paths relative to the dataroot)."""
    name, n = log.log_id, len(log.sweeps)
    rel = Path("sequences") / name
    scan_us = [start_us + int(round(t * 1e6)) for t in log.sweep_times_s]
    lidar_frames = []
    for i in range(n):
        path = rel / "lidar_velodyne" / f"{name}_sim_{iso(scan_us[i])}.npy"
        write_bytes(root / path, scan_bytes(log, i))
        lidar_frames.append({"filepath": str(path), "time": iso(scan_us[i]), "is_compensated": True})
    first_cam = scan_us[0] + CAMERA_AFTER_SCAN_US
    cam_us = [first_cam + j * CAMERA_INTERVAL_US for j in range(4 * (n - 1) + 1)]
    key_cam = 4 * (n // 2)
    key_us = cam_us[key_cam]
    camera_frames = [{"filepath": str(rel / "camera_front_blur" / f"{name}_sim_{iso(t)}.jpg"), "time": iso(t),
                      "height": IMAGE_WH[1], "width": IMAGE_WH[0]} for t in cam_us]
    record, ego_rel = ego_motion_record(log, start_us)
    write_text(root / rel / "ego_motion.json", json.dumps(record))
    write_oxts(root / rel / "oxts.hdf5", record)
    calib = {"FC": {"lidar_extrinsics": log.units[0].ego_SE3_sensor.tolist(), "extrinsics": EGO_SE3_CAMERA.tolist(),
                    "intrinsics": INTRINSICS.tolist(), "distortion": [0.0] * 4, "undistortion": [0.0] * 4,
                    "image_dimensions": list(IMAGE_WH), "field_of_view": [90.0, 59.4]}}
    write_text(root / rel / "calibration.json", json.dumps(calib))
    t0, t1 = iso(start_us + int(ego_rel[0])), iso(start_us + int(ego_rel[-1]))
    write_text(root / rel / "metadata.json", json.dumps({
        "sequence_id": name, "start_time": t0, "end_time": t1, "country_code": "SE", "collection_car": "sim",
        "longitude": 11.9746, "latitude": 57.7089}))
    objects = object_records(log, n // 2, key_us - start_us, name)
    write_text(root / rel / "annotations" / "object_detection.json", json.dumps(objects))
    return {"id": name, "start_time": t0, "end_time": t1, "keyframe_time": iso(key_us),
            "calibration_path": str(rel / "calibration.json"), "ego_motion_path": str(rel / "ego_motion.json"),
            "metadata_path": str(rel / "metadata.json"), "oxts_path": str(rel / "oxts.hdf5"),
            "vehicle_data_path": None,
            "annotations": {"object_detection": {"filepath": str(rel / "annotations" / "object_detection.json"),
                                                 "project": "object_detection"}},
            "camera_frames": {"front_blur": camera_frames}, "lidar_frames": {"velodyne": lidar_frames}}


def write_dataroot(root: str | Path, version: str, logs: list[ZodLog], seed: int = 0) -> Path:
    """Write simulated logs (``log.log_id`` = the sequence id) as the dataroot ``root``: the sequences'
    files first, the trainval list last, so a dataroot whose list exists is complete."""
    _check_version(version)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"{root}: output path exists and is not a directory")
    listing: dict[str, list[dict]] = {"train": [], "val": []}
    for k, log in enumerate(logs):
        info = write_sequence(root, log, scene_start_us(_T0_US, seed, k))
        write_text(root / "sequences" / log.log_id / "info.json", json.dumps(info))
        listing["train" if k % 2 == 0 else "val"].append(info)
    write_text(root / f"trainval-sequences-{version}.json", json.dumps(listing))
    return root


def _check_version(version: str) -> str:
    if version not in VERSIONS:
        raise ValueError(f"ZOD version must be one of {', '.join(VERSIONS)}, got {version!r}")
    return version


def simulate_zod(out_dir: str | Path, num_sequences: int, num_scans: int, seed: int = 0,
                 preset: str | SimConfig = "tiny", version: str = "mini", azimuth_step_deg: float = 0.4,
                 progress: bool = True) -> tuple[Path, list[ZodLog]]:
    """Write ``num_sequences`` simulated streets of ``num_scans`` 10 Hz scans as a ZOD Sequences dataroot
    ``out_dir``; returns the dataroot and the logs (with their ground truth)."""
    config = scene_sim_config(_check_version, version, num_sequences, preset, zod_sim_config, azimuth_step_deg)
    names = [f"{k:06d}" for k in range(num_sequences)]
    logs = simulate_logs(simulate_zod_scans, config, names, num_scans, seed, "simulate zod", progress)
    return write_dataroot(out_dir, version, logs, seed), logs
