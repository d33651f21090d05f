"""Simulated scenes written as a MAN TruckScenes dataroot (what ``truckscenes.TruckScenes`` loads).

    <root>/<version>/{attribute,calibrated_sensor,category,ego_motion_cabin,ego_motion_chassis,ego_pose,
                      instance,sample,sample_annotation,sample_data,scene,sensor,visibility}.json
    <root>/samples/<LIDAR>/<LIDAR>_<t_us>.pcd    keyframes (2 Hz)
    <root>/sweeps/<LIDAR>/<LIDAR>_<t_us>.pcd     the other sweeps (10 Hz in all)

The rig is the reference's pair of side LiDARs on the cabin corners, LIDAR_LEFT and LIDAR_RIGHT
(32 beams each here, −25° … +15°, 3.2 m up, yawed ±45°), spinning at 10 Hz and firing together, so
both sensors' sweeps share timestamps and ego poses. Points are binary PCD in each sensor's frame:
x, y, z, intensity (float32) and a per-point timestamp (uint64 µs: the sweep time), the fields the
devkit's ``LidarPointCloud.from_file`` reads. Every 5th sweep is a keyframe (a ``sample``, with a
keyframe sample_data per LiDAR); agents with a return in their box get ``sample_annotation``s as in
``scene_tables`` (global frame, size w, l, h, prev/next per instance). Scenes take official
TruckScenes names, train and val alternately. No cameras or radars; the ego-motion tables hold one
record per sweep (velocities from the trajectory), the weather table is left out (optional).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deltaflow.atomic_write import write_bytes
from deltaflow.data.nuscenes.tables import sensor_to_ego
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import LidarConfig, LidarUnitConfig, SimConfig
from deltaflow.sim.lidar import LidarUnit, SweepReturns, cast_sweep
from deltaflow.sim.nuscenes_writer import TimedLog
from deltaflow.sim.scene_dataroot import alternate_scene_names, scene_sim_config, simulate_logs, write_scenes
from deltaflow.sim.scene_tables import SceneTables, token
from deltaflow.sim.streets import generate_street_scene

SWEEP_INTERVAL_US = 100_000         # 10 Hz
KEYFRAME_EVERY = 5                  # 2 Hz keyframes
LIDARS = ("LIDAR_LEFT", "LIDAR_RIGHT")
ELEVATIONS_DEG = np.linspace(-25.0, 15.0, 32).round(3).tolist()
MOUNTS = {"LIDAR_LEFT": ((1.6, 1.2, 3.2), 45.0), "LIDAR_RIGHT": ((1.6, -1.2, 3.2), -45.0)}
_T0_US = 1_695_473_372_700_000      # a TruckScenes-like epoch (µs)
TABLES = ("attribute", "calibrated_sensor", "category", "ego_motion_cabin", "ego_motion_chassis", "ego_pose",
          "instance", "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")


def truckscenes_sim_config(base: SimConfig, azimuth_step_deg: float = 0.4) -> SimConfig:
    """``base``'s scene and noise with the two side LiDARs at 10 Hz."""
    cfg = base.model_copy(deep=True)
    units = [LidarUnitConfig(name=name, elevations_deg=ELEVATIONS_DEG, azimuth_step_deg=azimuth_step_deg,
                             translation_m=MOUNTS[name][0], rpy_deg=(0.0, 0.0, MOUNTS[name][1])).model_dump()
             for name in LIDARS]
    cfg.lidar = LidarConfig(**{**cfg.lidar.model_dump(), "units": units, "rotation_hz": 10.0,
                               "max_range_m": min(cfg.lidar.max_range_m, 120.0)})
    return cfg


class TruckLog(TimedLog):
    """A :class:`TimedLog` of several LiDARs: ``sweeps[i]`` holds all of them (ego frame, for the boxes'
    point counts and the analytic flow); ``unit_points[i][u]`` / ``unit_intensity[i][u]`` what each .pcd holds."""

    unit_points: list[list[np.ndarray]]
    unit_intensity: list[list[np.ndarray]]


def simulate_truck_sweeps(config: SimConfig, num_sweeps: int, rng: np.random.Generator, log_id: str,
                          on_sweep=None) -> TruckLog:
    """A new street ray-cast every 100 ms by each LiDAR of ``config.lidar``; points rounded through the
    files' float32 sensor frames, so ``sweeps[i].points_ego`` is what a reader of the .pcd files gets."""
    if num_sweeps < KEYFRAME_EVERY + 1:
        raise ValueError(f"a TruckScenes scene needs ≥ {KEYFRAME_EVERY + 1} sweeps (two keyframes), got {num_sweeps}")
    scene = generate_street_scene(config.scene, num_sweeps, rng)
    units = [LidarUnit.from_config(u) for u in config.lidar.units]
    times = np.arange(num_sweeps) * SWEEP_INTERVAL_US * 1e-6
    poses, sweeps, unit_points, unit_intensity = [], [], [], []
    for i, t_s in enumerate(times):
        parts, pts, inten = [], [], []
        for unit in units:
            ret = cast_sweep(scene, config.lidar, [unit], float(t_s), rng)
            p_sensor = transform_points(inverse_se3(unit.ego_SE3_sensor), ret.points_ego).astype(np.float32)
            ret.points_ego = sensor_to_ego(p_sensor, unit.ego_SE3_sensor)
            parts.append(ret)
            pts.append(p_sensor)
            inten.append(ret.intensity.astype(np.float32))
        sweeps.append(SweepReturns(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                                     ("points_ego", "intensity", "laser_number", "offset_ns", "object_id"))))
        unit_points.append(pts)
        unit_intensity.append(inten)
        poses.append(scene.city_SE3_ego(float(t_s)))
        if on_sweep is not None:
            on_sweep(i)
    log = TruckLog(log_id=log_id, scene=scene, units=units,
                   timestamps_ns=(np.arange(num_sweeps) * SWEEP_INTERVAL_US * 1000).astype(np.int64),
                   city_SE3_ego=np.stack(poses), sweeps=sweeps, sweep_times_s=times,
                   points_sensor=[np.concatenate(p) for p in unit_points])
    log.unit_points, log.unit_intensity = unit_points, unit_intensity
    return log


def pcd_bytes(points: np.ndarray, intensity: np.ndarray, timestamp_us: int) -> bytes:
    """A binary PCD of x, y, z, intensity (float32) and timestamp (uint64), one record per point."""
    rows = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                                        ("timestamp", "<u8")])
    rows["x"], rows["y"], rows["z"] = points[:, 0], points[:, 1], points[:, 2]
    rows["intensity"], rows["timestamp"] = intensity, timestamp_us
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity timestamp\n"
              f"SIZE 4 4 4 4 8\nTYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH {len(rows)}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(rows)}\nDATA binary\n")
    return header.encode() + rows.tobytes()


def default_scene_names(version: str, num_scenes: int) -> list[str]:
    """Official names, train and val alternately."""
    from deltaflow.data.truckscenes.splits import scene_names

    return alternate_scene_names(scene_names, version, num_scenes)


class _Tables(SceneTables):
    """The JSON tables of one dataroot, filled scene by scene."""

    def __init__(self):
        from deltaflow.data.truckscenes.categories import TRUCKSCENES_TO_AV2

        super().__init__(TABLES, TRUCKSCENES_TO_AV2, LIDARS)

    def add_scene(self, root: Path, index: int, log: TruckLog, t0_us: int) -> None:
        name, n = log.log_id, len(log.sweeps)
        stamps = [t0_us + i * SWEEP_INTERVAL_US for i in range(n)]
        keys, sample_tokens = self.add_samples(name, stamps, KEYFRAME_EVERY)
        ego_tokens = [token(name, "ego_pose", i) for i in range(n)]
        for i in range(n):
            pose = log.city_SE3_ego[i]
            self.add_ego_pose(ego_tokens[i], stamps[i], pose)
            v = (log.city_SE3_ego[min(i + 1, n - 1)][:3, 3] - log.city_SE3_ego[max(i - 1, 0)][:3, 3])
            v = inverse_se3(pose)[:3, :3] @ (v / max(1, min(i + 1, n - 1) - max(i - 1, 0)) / (SWEEP_INTERVAL_US * 1e-6))
            for table in ("ego_motion_cabin", "ego_motion_chassis"):
                self.t[table].append({"token": token(name, table, i), "timestamp": stamps[i], "vx": v[0], "vy": v[1],
                                      "vz": v[2], "ax": 0.0, "ay": 0.0, "az": 0.0, "yaw": 0.0, "pitch": 0.0,
                                      "roll": 0.0, "yaw_rate": 0.0, "pitch_rate": 0.0, "roll_rate": 0.0})
        for u, (channel, unit) in enumerate(zip(LIDARS, log.units)):
            cs_token = token(name, "calibrated_sensor", channel)
            self.add_calibrated_sensor(cs_token, channel, unit.ego_SE3_sensor)
            sd_tokens = [token(name, "sample_data", channel, i) for i in range(n)]
            for i in range(n):
                rel = f"{'samples' if i % KEYFRAME_EVERY == 0 else 'sweeps'}/{channel}/{channel}_{stamps[i]}.pcd"
                write_bytes(root / rel, pcd_bytes(log.unit_points[i][u], log.unit_intensity[i][u], stamps[i]))
                self.add_sample_data(sd_tokens, i, sample_tokens, KEYFRAME_EVERY, ego_tokens[i], cs_token, stamps[i],
                                     rel)
        self.add_annotations(name, log, keys, sample_tokens)
        self.add_scene_record(name, log, sample_tokens)


def write_dataroot(root: str | Path, version: str, logs: list[TruckLog], seed: int = 0) -> Path:
    """Write simulated logs (``log.log_id`` = the scene name) as the dataroot ``root``: the sweep files
    first, the tables last, so a dataroot whose tables exist is complete."""
    from deltaflow.data.truckscenes.splits import check_version

    return write_scenes(root, version, logs, seed, check_version, _Tables(), _T0_US)


def simulate_truckscenes(out_dir: str | Path, num_scenes: int, num_sweeps: int, seed: int = 0,
                         preset: str | SimConfig = "tiny", version: str = "v1.0-mini",
                         azimuth_step_deg: float = 0.4, progress: bool = True) -> tuple[Path, list[TruckLog]]:
    """Write ``num_scenes`` simulated streets of ``num_sweeps`` 10 Hz sweeps as a TruckScenes dataroot
    ``out_dir``; returns the dataroot and the logs (with their ground truth)."""
    from deltaflow.data.truckscenes.splits import check_version

    config = scene_sim_config(check_version, version, num_scenes, preset, truckscenes_sim_config, azimuth_step_deg)
    logs = simulate_logs(simulate_truck_sweeps, config, default_scene_names(version, num_scenes), num_sweeps, seed,
                         "simulate truckscenes", progress)
    return write_dataroot(out_dir, version, logs, seed), logs
