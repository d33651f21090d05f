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

import hashlib
import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from deltaflow.atomic_write import write_bytes, write_text
from deltaflow.data.nuscenes.tables import sensor_to_ego
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import LidarConfig, LidarUnitConfig, SimConfig
from deltaflow.sim.lidar import LidarUnit, cast_sweep
from deltaflow.sim.simulate import log_rng
from deltaflow.sim.simulated_log import SimulatedLog
from deltaflow.sim.scene import Scene
from deltaflow.sim.streets import generate_street_scene

SWEEP_INTERVAL_US = 50_000          # 20 Hz
KEYFRAME_EVERY = 10                 # one keyframe per 10 sweeps: 2 Hz
CHANNEL = "LIDAR_TOP"
HDL32E_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32).round(3).tolist()
_T0_US = 1_532_402_927_647_951      # a nuScenes-like epoch (µs); each scene starts at a seeded offset

# Simulator categories → (nuScenes class, attributes besides the motion state). BOLLARD has no class.
SIM_TO_NUSCENES: dict[str, tuple[str, tuple[str, ...]]] = {
    "REGULAR_VEHICLE": ("vehicle.car", ()),
    "LARGE_VEHICLE": ("vehicle.construction", ()),
    "BUS": ("vehicle.bus.rigid", ()),
    "BOX_TRUCK": ("vehicle.truck", ()),
    "PEDESTRIAN": ("human.pedestrian.adult", ()),
    "BICYCLIST": ("vehicle.bicycle", ("cycle.with_rider",)),
    "MOTORCYCLIST": ("vehicle.motorcycle", ("cycle.with_rider",)),
    "WHEELED_DEVICE": ("human.pedestrian.personal_mobility", ()),
    "CONSTRUCTION_CONE": ("movable_object.trafficcone", ()),
}
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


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


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _quat_wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return (q if q[0] >= 0 else -q).tolist()


def default_scene_names(version: str, num_scenes: int) -> list[str]:
    """Official names, train and val alternately (so even two scenes fill both splits)."""
    from deltaflow.data.nuscenes.splits import scene_names

    train, val = scene_names(version, "train"), scene_names(version, "val")
    out = []
    for k in range(num_scenes):
        pool, j = (train, k // 2) if k % 2 == 0 else (val, k // 2)
        if j >= len(pool):
            raise ValueError(f"{version} has only {len(train)} train and {len(val)} val scenes; asked for {num_scenes}")
        out.append(pool[j])
    return out


class _Tables:
    """The JSON tables of one dataroot, filled scene by scene."""

    def __init__(self):
        self.t = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor",
                                        "calibrated_sensor", "ego_pose", "log", "scene", "sample", "sample_data",
                                        "sample_annotation", "map")}
        from deltaflow.data.nuscenes.categories import NUSCENES_TO_AV2

        for name in NUSCENES_TO_AV2:
            self.t["category"].append({"token": _token("category", name), "name": name, "description": name})
        for name in ATTRIBUTES:
            self.t["attribute"].append({"token": _token("attribute", name), "name": name, "description": name})
        for token, level in VISIBILITY:
            self.t["visibility"].append({"token": token, "level": level, "description": f"visibility {level}"})
        self.t["sensor"].append({"token": _token("sensor", CHANNEL), "channel": CHANNEL, "modality": "lidar"})

    def add_scene(self, root: Path, name: str, index: int, log: TimedLog, t0_us: int, location: str) -> None:
        t = self.t
        logfile = f"n015-sim-{index:04d}"
        log_token, scene_token = _token(name, "log"), _token(name, "scene")
        cs_token = _token(name, "calibrated_sensor")
        ego_SE3_sensor = log.units[0].ego_SE3_sensor
        t["calibrated_sensor"].append({"token": cs_token, "sensor_token": _token("sensor", CHANNEL),
                                       "translation": ego_SE3_sensor[:3, 3].tolist(),
                                       "rotation": _quat_wxyz(ego_SE3_sensor[:3, :3]), "camera_intrinsic": []})
        t["log"].append({"token": log_token, "logfile": logfile, "vehicle": "n015", "date_captured": "2018-07-24",
                         "location": location})
        n = len(log.sweeps)
        stamps = [t0_us + i * SWEEP_INTERVAL_US for i in range(n)]
        keys = list(range(0, n, KEYFRAME_EVERY))
        sample_tokens = [_token(name, "sample", k) for k in keys]
        for j, k in enumerate(keys):
            t["sample"].append({"token": sample_tokens[j], "timestamp": stamps[k], "scene_token": scene_token,
                                "prev": sample_tokens[j - 1] if j else "",
                                "next": sample_tokens[j + 1] if j + 1 < len(keys) else ""})
        sd_tokens = [_token(name, "sample_data", i) for i in range(n)]
        for i in range(n):
            is_key = i % KEYFRAME_EVERY == 0
            folder = "samples" if is_key else "sweeps"
            rel = f"{folder}/{CHANNEL}/{logfile}__{CHANNEL}__{stamps[i]}.pcd.bin"
            _write_pcd_bin(root / rel, log, i)
            pose = log.city_SE3_ego[i]
            ego_token = _token(name, "ego_pose", i)
            t["ego_pose"].append({"token": ego_token, "timestamp": stamps[i], "rotation": _quat_wxyz(pose[:3, :3]),
                                  "translation": pose[:3, 3].tolist()})
            owner = min(-(-i // KEYFRAME_EVERY), len(keys) - 1)     # this keyframe's sample, else the next one's
            t["sample_data"].append({
                "token": sd_tokens[i], "sample_token": sample_tokens[owner], "ego_pose_token": ego_token,
                "calibrated_sensor_token": cs_token, "timestamp": stamps[i], "fileformat": "pcd",
                "is_key_frame": is_key, "height": 0, "width": 0, "filename": rel,
                "prev": sd_tokens[i - 1] if i else "", "next": sd_tokens[i + 1] if i + 1 < n else ""})
        self._annotations(name, log, keys, sample_tokens)
        t["scene"].append({"token": scene_token, "name": name, "description": f"simulated street ({log.log_id})",
                           "log_token": log_token, "nbr_samples": len(keys), "first_sample_token": sample_tokens[0],
                           "last_sample_token": sample_tokens[-1]})

    def _annotations(self, name: str, log: TimedLog, keys: list[int], sample_tokens: list[str]) -> None:
        per_agent: dict[int, list[dict]] = {}
        for j, k in enumerate(keys):
            ego_poses, lwh = log.agent_boxes(k)
            counts = log.num_interior_points(k)
            for a, agent in enumerate(log.scene.agents):
                if agent.category not in SIM_TO_NUSCENES or counts[a] == 0:
                    continue       # no nuScenes class, or nothing seen: not annotated (as nuScenes)
                box = log.city_SE3_ego[k] @ ego_poses[a]
                per_agent.setdefault(a, []).append({
                    "token": _token(name, "ann", a, k), "sample_token": sample_tokens[j],
                    "instance_token": _token(name, "instance", a), "visibility_token": "4",
                    "attribute_tokens": [_token("attribute", x) for x in _attributes(log, a, k)],
                    "translation": box[:3, 3].tolist(), "size": [lwh[a, 1], lwh[a, 0], lwh[a, 2]],
                    "rotation": _quat_wxyz(box[:3, :3]), "num_lidar_pts": int(counts[a]), "num_radar_pts": 0})
        for a, anns in per_agent.items():
            for m, ann in enumerate(anns):
                ann["prev"] = anns[m - 1]["token"] if m else ""
                ann["next"] = anns[m + 1]["token"] if m + 1 < len(anns) else ""
                self.t["sample_annotation"].append(ann)
            category = SIM_TO_NUSCENES[log.scene.agents[a].category][0]
            self.t["instance"].append({"token": _token(name, "instance", a), "category_token": _token("category", category),
                                       "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                       "last_annotation_token": anns[-1]["token"]})

    def write(self, root: Path, version: str) -> None:
        self.t["map"] = [{"token": _token("map"), "log_tokens": [r["token"] for r in self.t["log"]],
                          "category": "semantic_prior", "filename": f"maps/{_token('map')}.png"}]
        write_bytes(root / self.t["map"][0]["filename"], _blank_png(8, 8))   # NuScenes() opens it
        for name, rows in self.t.items():
            write_text(root / version / f"{name}.json", json.dumps(rows, indent=0))


def _blank_png(width: int, height: int) -> bytes:
    """An all-zero 8-bit greyscale PNG (the map's "semantic prior" image: no drivable area drawn)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    raw = b"".join(b"\x00" + bytes(width) for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _attributes(log: TimedLog, a: int, k: int) -> list[str]:
    agent = log.scene.agents[a]
    _, extra = SIM_TO_NUSCENES[agent.category]
    t = log.time_s(k)
    dt = 0.05
    p0, _ = agent.trajectory.at(max(t - dt, 0.0))
    p1, _ = agent.trajectory.at(t + dt)
    moving = float(np.linalg.norm(p1 - p0)) / (t + dt - max(t - dt, 0.0)) > 0.2
    if agent.category in ("PEDESTRIAN", "WHEELED_DEVICE"):
        state = ["pedestrian.moving" if moving else "pedestrian.standing"]
    elif agent.category == "CONSTRUCTION_CONE":
        state = []
    elif agent.category in ("BICYCLIST", "MOTORCYCLIST"):
        state = []
    else:
        state = ["vehicle.moving" if moving else ("vehicle.parked" if agent.trajectory.is_static else "vehicle.stopped")]
    return list(extra) + state


def _write_pcd_bin(path: Path, log: TimedLog, i: int) -> None:
    sweep = log.sweeps[i]
    rows = np.column_stack([log.points_sensor[i], sweep.intensity.astype(np.float32),
                            sweep.laser_number.astype(np.float32)]).astype(np.float32)
    write_bytes(path, rows.tobytes())


def write_dataroot(root: str | Path, version: str, logs: list[TimedLog], seed: int = 0) -> Path:
    """Write simulated logs (``log.log_id`` = the scene name) as the dataroot ``root``: the sweep files
    first, the tables last, so a dataroot whose tables exist is complete."""
    from deltaflow.data.nuscenes.splits import check_version

    check_version(version)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"{root}: output path exists and is not a directory")
    tables = _Tables()
    for k, log in enumerate(logs):
        t0_us = _T0_US + int(np.random.default_rng([int(seed), k]).integers(0, 10**6)) * 1_000_000
        tables.add_scene(root, log.log_id, k, log, t0_us, location="singapore-onenorth")
    tables.write(root, version)
    return root


def simulate_nuscenes(out_dir: str | Path, num_scenes: int, num_sweeps: int, seed: int = 0,
                      preset: str | SimConfig = "tiny", version: str = "v1.0-mini",
                      scene_names: list[str] | None = None, azimuth_step_deg: float = 0.4,
                      progress: bool = True) -> tuple[Path, list[TimedLog]]:
    """Write ``num_scenes`` simulated streets of ``num_sweeps`` 20 Hz sweeps as a nuScenes dataroot
    ``out_dir`` (tables of ``version``); returns the dataroot and the logs (with their ground truth)."""
    from deltaflow.data.nuscenes.splits import check_version
    from deltaflow.sim.presets import get_preset

    check_version(version)
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be ≥ 1, got {num_scenes}")
    config = nuscenes_sim_config(get_preset(preset) if isinstance(preset, str) else preset, azimuth_step_deg)
    names = scene_names or default_scene_names(version, num_scenes)
    if len(names) != num_scenes or len(set(names)) != num_scenes:
        raise ValueError(f"need {num_scenes} distinct scene names, got {names}")
    logs = []
    with tqdm(total=num_scenes * num_sweeps, desc="simulate nuscenes", unit="sweep", disable=not progress) as bar:
        for k, name in enumerate(names):
            logs.append(simulate_sweeps(config, num_sweeps, log_rng(seed, k), log_id=name,
                                        on_sweep=lambda _i: bar.update(1)))
    return write_dataroot(out_dir, version, logs, seed), logs
