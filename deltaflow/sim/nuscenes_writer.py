"""Simulated scenes written as a nuScenes dataroot (what ``nuscenes.NuScenes`` loads).

    <root>/<version>/{category,attribute,visibility,instance,sensor,calibrated_sensor,ego_pose,log,
                      scene,sample,sample_data,sample_annotation,map}.json
    <root>/samples/LIDAR_TOP/<logfile>__LIDAR_TOP__<t_us>.pcd.bin    keyframes (2 Hz)
    <root>/sweeps/LIDAR_TOP/<logfile>__LIDAR_TOP__<t_us>.pcd.bin     the other sweeps (20 Hz in all)

Points are in the LIDAR_TOP frame, 5 float32 columns (x, y, z, intensity, ring index), as the
devkit's ``LidarPointCloud.from_file`` reads them. The rig is one 32-beam unit like nuScenes'
HDL-32E (−30.67° … +10.67°, mounted 1.84 m up, x to the right: yaw −90°) spinning at 20 Hz.
Every 10th sweep (0.5 s) is a keyframe (a ``sample``); each agent with at least one return in its
box at a keyframe gets a ``sample_annotation`` (global frame, size as w, l, h), chained per
instance with prev/next. A sweep between two keyframes belongs to the later one's sample (the
devkit's ``get_boxes`` interpolates from the previous sample to it). Scenes take official scene
names (train and val alternately by default), so ``deltaflow preprocess nuscenes --split`` finds
them. No cameras or radars: visibility is "4" on every box and ``num_radar_pts`` is 0; the map
table names one map for all logs, with a blank placeholder image (nothing here reads it).
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltaflow.atomic_write import write_bytes
from deltaflow.data.nuscenes.tables import sensor_to_ego
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import LidarConfig, LidarUnitConfig, SimConfig
from deltaflow.sim.lidar import LidarUnit, cast_sweep
from deltaflow.sim.scene import Scene
from deltaflow.sim.scene_dataroot import alternate_scene_names, scene_sim_config, simulate_logs, write_scenes
from deltaflow.sim.scene_tables import SceneTables, token
from deltaflow.sim.simulated_log import SimulatedLog
from deltaflow.sim.streets import generate_street_scene

SWEEP_INTERVAL_US = 50_000          # 20 Hz
KEYFRAME_EVERY = 10                 # one keyframe per 10 sweeps: 2 Hz
CHANNEL = "LIDAR_TOP"
HDL32E_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32).round(3).tolist()
_T0_US = 1_532_402_927_647_951      # a nuScenes-like epoch (µs); each scene starts at a seeded offset


@dataclass
class TimedLog(SimulatedLog):
    """A :class:`SimulatedLog` whose sweeps are at arbitrary times ``sweep_times_s`` (from the first)."""

    sweep_times_s: np.ndarray | None = None
    points_sensor: list[np.ndarray] | None = None   # (N, 3) float32 per sweep: what the .pcd.bin holds

    @property
    def frame_interval_s(self) -> float:
        return float(np.median(np.diff(self.sweep_times_s)))

    def time_s(self, i: int) -> float:
        return float(self.sweep_times_s[i])

    def subset(self, indices) -> "TimedLog":
        """The sweeps ``indices`` only (e.g. the 10 Hz frames): ``analytic_flow(k)`` is then k → k+1 of them."""
        idx = list(indices)
        return TimedLog(log_id=self.log_id, scene=self.scene, units=self.units,
                        timestamps_ns=self.timestamps_ns[idx], city_SE3_ego=self.city_SE3_ego[idx],
                        sweeps=[self.sweeps[i] for i in idx], sweep_times_s=self.sweep_times_s[idx],
                        points_sensor=[self.points_sensor[i] for i in idx])


def nuscenes_sim_config(base: SimConfig, azimuth_step_deg: float = 0.4) -> SimConfig:
    """``base``'s scene and noise with the LIDAR_TOP rig (HDL-32E-like, 20 Hz)."""
    cfg = base.model_copy(deep=True)
    unit = LidarUnitConfig(name=CHANNEL, elevations_deg=HDL32E_ELEVATIONS_DEG, azimuth_step_deg=azimuth_step_deg,
                           translation_m=(0.943713, 0.0, 1.84023), rpy_deg=(0.0, 0.0, -90.0))
    cfg.lidar = LidarConfig(**{**cfg.lidar.model_dump(), "units": [unit.model_dump()], "rotation_hz": 20.0,
                               "max_range_m": min(cfg.lidar.max_range_m, 100.0)})
    return cfg


def simulate_sweeps(config: SimConfig, num_sweeps: int, rng: np.random.Generator, log_id: str,
                    on_sweep=None) -> TimedLog:
    """A new street (``config.scene``) ray-cast every 50 ms with ``config.lidar``."""
    if num_sweeps < KEYFRAME_EVERY + 1:
        raise ValueError(f"a nuScenes scene needs ≥ {KEYFRAME_EVERY + 1} sweeps (two keyframes), got {num_sweeps}")
    duration_s = (num_sweeps - 1) * SWEEP_INTERVAL_US * 1e-6
    # The street generator sizes trajectories for 10 Hz frames: enough of them to cover the last sweep.
    scene = generate_street_scene(config.scene, int(np.ceil(duration_s / 0.1)) + 1, rng)
    return render_sweeps(scene, config.lidar, num_sweeps, rng, log_id, on_sweep)


def render_sweeps(scene: Scene, lidar: LidarConfig, num_sweeps: int, rng: np.random.Generator, log_id: str,
                  on_sweep=None) -> TimedLog:
    """Ray-cast ``num_sweeps`` sweeps of ``scene`` 50 ms apart (as ``simulate.render_log`` does at 10 Hz).
    Points are rounded through the file's float32 sensor frame, so ``sweeps[i].points_ego`` is exactly
    what a reader of the .pcd.bin gets back in the ego frame."""
    units = [LidarUnit.from_config(u) for u in lidar.units]
    if len(units) != 1:
        raise ValueError(f"nuScenes has one LIDAR_TOP unit; the rig has {len(units)}")
    ego_SE3_sensor = units[0].ego_SE3_sensor
    times = np.arange(num_sweeps) * SWEEP_INTERVAL_US * 1e-6
    poses, sweeps, sensor_points = [], [], []
    for i, t_s in enumerate(times):
        ret = cast_sweep(scene, lidar, units, float(t_s), rng)
        p_sensor = transform_points(inverse_se3(ego_SE3_sensor), ret.points_ego).astype(np.float32)
        ret.points_ego = sensor_to_ego(p_sensor, ego_SE3_sensor)
        sweeps.append(ret)
        sensor_points.append(p_sensor)
        poses.append(scene.city_SE3_ego(float(t_s)))
        if on_sweep is not None:
            on_sweep(i)
    return TimedLog(log_id=log_id, scene=scene, units=units,
                    timestamps_ns=(np.arange(num_sweeps) * SWEEP_INTERVAL_US * 1000).astype(np.int64),
                    city_SE3_ego=np.stack(poses), sweeps=sweeps, sweep_times_s=times,
                    points_sensor=sensor_points)


def default_scene_names(version: str, num_scenes: int) -> list[str]:
    """Official names, train and val alternately (so even two scenes fill both splits)."""
    from deltaflow.data.nuscenes.splits import scene_names

    return alternate_scene_names(scene_names, version, num_scenes)


class _Tables(SceneTables):
    """The JSON tables of one dataroot, filled scene by scene."""

    def __init__(self):
        from deltaflow.data.nuscenes.categories import NUSCENES_TO_AV2

        super().__init__(("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map"),
                         NUSCENES_TO_AV2, [CHANNEL])

    def add_scene(self, root: Path, index: int, log: TimedLog, t0_us: int) -> None:
        name, logfile = log.log_id, f"n015-sim-{index:04d}"
        cs_token = token(name, "calibrated_sensor")
        self.add_calibrated_sensor(cs_token, CHANNEL, log.units[0].ego_SE3_sensor)
        self.t["log"].append({"token": token(name, "log"), "logfile": logfile, "vehicle": "n015",
                              "date_captured": "2018-07-24", "location": "singapore-onenorth"})
        n = len(log.sweeps)
        stamps = [t0_us + i * SWEEP_INTERVAL_US for i in range(n)]
        keys, sample_tokens = self.add_samples(name, stamps, KEYFRAME_EVERY)
        sd_tokens = [token(name, "sample_data", i) for i in range(n)]
        for i in range(n):
            folder = "samples" if i % KEYFRAME_EVERY == 0 else "sweeps"
            rel = f"{folder}/{CHANNEL}/{logfile}__{CHANNEL}__{stamps[i]}.pcd.bin"
            _write_pcd_bin(root / rel, log, i)
            ego_token = token(name, "ego_pose", i)
            self.add_ego_pose(ego_token, stamps[i], log.city_SE3_ego[i])
            self.add_sample_data(sd_tokens, i, sample_tokens, KEYFRAME_EVERY, ego_token, cs_token, stamps[i], rel)
        self.add_annotations(name, log, keys, sample_tokens)
        self.add_scene_record(name, log, sample_tokens)

    def write(self, root: Path, version: str) -> None:
        self.t["map"] = [{"token": token("map"), "log_tokens": [r["token"] for r in self.t["log"]],
                          "category": "semantic_prior", "filename": f"maps/{token('map')}.png"}]
        write_bytes(root / self.t["map"][0]["filename"], _blank_png(8, 8))   # NuScenes() opens it
        super().write(root, version)


def _blank_png(width: int, height: int) -> bytes:
    """An all-zero 8-bit greyscale PNG (the map's "semantic prior" image: no drivable area drawn)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    raw = b"".join(b"\x00" + bytes(width) for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _write_pcd_bin(path: Path, log: TimedLog, i: int) -> None:
    sweep = log.sweeps[i]
    rows = np.column_stack([log.points_sensor[i], sweep.intensity.astype(np.float32),
                            sweep.laser_number.astype(np.float32)]).astype(np.float32)
    write_bytes(path, rows.tobytes())


def write_dataroot(root: str | Path, version: str, logs: list[TimedLog], seed: int = 0) -> Path:
    """Write simulated logs (``log.log_id`` = the scene name) as the dataroot ``root``: the sweep files
    first, the tables last, so a dataroot whose tables exist is complete."""
    from deltaflow.data.nuscenes.splits import check_version

    return write_scenes(root, version, logs, seed, check_version, _Tables(), _T0_US)


def simulate_nuscenes(out_dir: str | Path, num_scenes: int, num_sweeps: int, seed: int = 0,
                      preset: str | SimConfig = "tiny", version: str = "v1.0-mini",
                      scene_names: list[str] | None = None, azimuth_step_deg: float = 0.4,
                      progress: bool = True) -> tuple[Path, list[TimedLog]]:
    """Write ``num_scenes`` simulated streets of ``num_sweeps`` 20 Hz sweeps as a nuScenes dataroot
    ``out_dir`` (tables of ``version``); returns the dataroot and the logs (with their ground truth)."""
    from deltaflow.data.nuscenes.splits import check_version

    config = scene_sim_config(check_version, version, num_scenes, preset, nuscenes_sim_config, azimuth_step_deg)
    names = scene_names or default_scene_names(version, num_scenes)
    if len(names) != num_scenes or len(set(names)) != num_scenes:
        raise ValueError(f"need {num_scenes} distinct scene names, got {names}")
    logs = simulate_logs(simulate_sweeps, config, names, num_sweeps, seed, "simulate nuscenes", progress)
    return write_dataroot(out_dir, version, logs, seed), logs
