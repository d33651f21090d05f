"""Top level: simulate logs in memory (with their analytic ground truth) and write them as AV2 logs.

``simulate_dataset`` is the public API (the CLI and ``deltaflow demo`` call it); ``simulate_log``
returns a :class:`SimulatedLog` that also knows, for every return, which object it hit, so tests can
compare the official loader's flow with the simulator's own.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from deltaflow.atomic_write import write_text
from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import FRAME_INTERVAL_NS, LidarConfig, SimConfig
from deltaflow.sim.lidar import LidarUnit, SweepReturns, cast_sweep
from deltaflow.sim.scene import Scene
from deltaflow.sim.streets import generate_street_scene, make_uuid

_TIMESTAMP_BASE_NS = 315_960_000_000_000_000   # AV2-like epoch; each log starts at a seeded offset
MANIFEST_NAME = "simulation.json"
_PARTIAL_DIR = ".partial"                      # logs are built here, then renamed into place


@dataclass
class SimulatedLog:
    log_id: str
    scene: Scene
    units: list[LidarUnit]
    timestamps_ns: np.ndarray        # (F,) int64, FRAME_INTERVAL_NS apart
    city_SE3_ego: np.ndarray         # (F, 4, 4) float64
    sweeps: list[SweepReturns]       # points_ego already rounded to float32 (what the files hold)

    @property
    def frame_interval_s(self) -> float:
        return FRAME_INTERVAL_NS * 1e-9

    def time_s(self, i: int) -> float:
        return i * self.frame_interval_s

    def agent_boxes(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Annotated cuboids at sweep i: ego_SE3_box (A, 4, 4) and size lwh (A, 3)."""
        ego_SE3_city = inverse_se3(self.city_SE3_ego[i])
        poses = np.stack([ego_SE3_city @ a.city_SE3_object(self.scene.ground, self.time_s(i))
                          for a in self.scene.agents]) if self.scene.agents else np.zeros((0, 4, 4))
        lwh = np.stack([a.annotation_lwh for a in self.scene.agents]) if self.scene.agents else np.zeros((0, 3))
        return poses, lwh

    def num_interior_points(self, i: int) -> np.ndarray:
        """(A,) number of returns of sweep i inside each annotated cuboid (closed box test)."""
        poses, lwh = self.agent_boxes(i)
        pts = self.sweeps[i].points_ego.astype(np.float64)
        order = np.argsort(pts[:, 0], kind="stable")   # x-sorted: each box reads a contiguous slice
        xs = pts[order, 0]
        counts = np.zeros(len(poses), dtype=np.int64)
        for k in range(len(poses)):
            half = 0.5 * lwh[k]
            r = float(np.linalg.norm(half))
            cx = poses[k, 0, 3]
            lo, hi = np.searchsorted(xs, cx - r, "left"), np.searchsorted(xs, cx + r, "right")
            local = transform_points(inverse_se3(poses[k]), pts[order[lo:hi]])
            counts[k] = int(np.all(np.abs(local) <= half, axis=1).sum())
        return counts

    def analytic_flow(self, i: int) -> dict[str, np.ndarray]:
        """Ground truth for the returns of sweep i → i+1, in the ego frame at i (metres per frame).

        A return of agent k moves with k's rigid motion between the two sweep times; every other
        return is static, so its flow is the ego motion ``ego1_SE3_ego0 · p − p`` (float64).
        ``instance`` = agent index + 1 (0 = none), ``category`` = AV2 index (0 = NONE).
        """
        if not 0 <= i < len(self.sweeps) - 1:
            raise ValueError(f"analytic_flow: sweep index {i} has no next sweep (log has {len(self.sweeps)})")
        sweep = self.sweeps[i]
        p0_ego = sweep.points_ego.astype(np.float64)
        p0_city = transform_points(self.city_SE3_ego[i], p0_ego)
        p1_city = p0_city.copy()
        n_agents = len(self.scene.agents)
        is_agent = (sweep.object_id >= 1) & (sweep.object_id <= n_agents)
        instance = np.where(is_agent, sweep.object_id, 0).astype(np.int64)
        category = np.zeros(len(p0_ego), dtype=np.uint8)
        g, t0, t1 = self.scene.ground, self.time_s(i), self.time_s(i + 1)
        for k in np.unique(instance[is_agent]):
            agent = self.scene.agents[k - 1]
            T = agent.city_SE3_object(g, t1) @ inverse_se3(agent.city_SE3_object(g, t0))
            m = instance == k
            p1_city[m] = transform_points(T, p0_city[m])
            category[m] = CATEGORY_TO_INDEX[agent.category]
        p1_ego1 = transform_points(inverse_se3(self.city_SE3_ego[i + 1]), p1_city)
        return {"flow": (p1_ego1 - p0_ego).astype(np.float32), "instance": instance, "category": category}


def simulate_log(config: SimConfig, num_frames: int, rng: np.random.Generator,
                 on_sweep: Callable[[str, int, SweepReturns], None] | None = None) -> SimulatedLog:
    """Generate one street and ray-cast ``num_frames`` sweeps (deterministic given ``rng``).

    ``on_sweep(log_id, timestamp_ns, sweep)`` runs after each sweep (to write it and show progress).
    """
    if num_frames < 2:
        raise ValueError(f"num_frames must be ≥ 2 (a scene-flow pair), got {num_frames}")
    log_id = make_uuid(rng)
    t0_ns = _TIMESTAMP_BASE_NS + int(rng.integers(0, 10**9)) * 1_000_000
    scene = generate_street_scene(config.scene, num_frames, rng)
    return render_log(scene, config.lidar, num_frames, rng, log_id, t0_ns, on_sweep)


def render_log(scene: Scene, lidar: LidarConfig, num_frames: int, rng: np.random.Generator,
               log_id: str, t0_ns: int = _TIMESTAMP_BASE_NS,
               on_sweep: Callable[[str, int, SweepReturns], None] | None = None) -> SimulatedLog:
    """Ray-cast ``num_frames`` sweeps of a given scene, ``FRAME_INTERVAL_NS`` apart from ``t0_ns``."""
    units = [LidarUnit.from_config(u) for u in lidar.units]
    timestamps = int(t0_ns) + np.arange(num_frames, dtype=np.int64) * FRAME_INTERVAL_NS
    poses, sweeps = [], []
    for i in range(num_frames):
        t_s = i * FRAME_INTERVAL_NS * 1e-9
        ret = cast_sweep(scene, lidar, units, t_s, rng)
        ret.points_ego = ret.points_ego.astype(np.float32)   # the file's precision, used for the GT too
        sweeps.append(ret)
        poses.append(scene.city_SE3_ego(t_s))
        if on_sweep is not None:
            on_sweep(log_id, int(timestamps[i]), ret)
    return SimulatedLog(log_id=log_id, scene=scene, units=units, timestamps_ns=timestamps,
                        city_SE3_ego=np.stack(poses), sweeps=sweeps)


def log_rng(seed: int, log_index: int) -> np.random.Generator:
    """Independent stream per log: log k is the same whatever the number of logs asked for."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(log_index)]))


def simulate_dataset(out_dir: str | Path, num_logs: int, num_frames: int, seed: int = 0,
                     preset: str | SimConfig = "av2", motion_distortion: bool | None = None,
                     progress: bool = True) -> list[Path]:
    """Write ``num_logs`` simulated logs as ``out_dir/<log_id>/`` in the raw AV2 sensor layout.

    Sweeps are 10 Hz (``FRAME_INTERVAL_NS`` = 100 ms apart). Resumable: a log directory appears only
    once complete (built under ``out_dir/.partial`` and renamed), and logs already present are kept.
    ``out_dir/simulation.json`` records the arguments; resuming with different ones is an error.
    ``motion_distortion`` (None = the preset's setting) switches the rolling shutter on or off.
    Returns the log directories in log order.
    """
    from deltaflow.sim.av2_writer import write_log, write_sweep
    from deltaflow.sim.presets import get_preset

    if num_logs < 1:
        raise ValueError(f"num_logs must be ≥ 1, got {num_logs}")
    if num_frames < 2:
        raise ValueError(f"num_frames must be ≥ 2 (a scene-flow pair), got {num_frames}")
    config = get_preset(preset) if isinstance(preset, str) else preset.model_copy(deep=True)
    if motion_distortion is not None:
        config.lidar.motion_distortion = bool(motion_distortion)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir}: output path exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": "argoverse2-sensor", "generator": "deltaflow.sim", "seed": int(seed),
        "num_frames": int(num_frames), "frame_interval_ns": FRAME_INTERVAL_NS,
        "preset": preset if isinstance(preset, str) else "custom", "config": config.model_dump(mode="json"),
        "logs": {},
    }
    manifest_path = out_dir / MANIFEST_NAME
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        for key in ("seed", "num_frames", "config"):
            if old.get(key) != manifest[key]:
                raise ValueError(f"{manifest_path}: holds logs simulated with a different {key} "
                                 f"({old.get(key)!r}); use another OUT_DIR or the same arguments")
        manifest["logs"] = old.get("logs", {})

    partial_root = out_dir / _PARTIAL_DIR
    bar = tqdm(total=num_logs * num_frames, desc="simulate", unit="sweep", disable=not progress)
    log_dirs = []
    try:
        for k in range(num_logs):
            rng = log_rng(seed, k)
            log_id = make_uuid(np.random.default_rng(np.random.SeedSequence([int(seed), k])))
            final = out_dir / log_id
            if final.is_dir() and manifest["logs"].get(log_id) == k:
                bar.update(num_frames)
                log_dirs.append(final)
                continue
            tmp = partial_root / log_id
            shutil.rmtree(tmp, ignore_errors=True)

            def on_sweep(_log_id, ts, sweep, tmp=tmp):
                write_sweep(tmp, ts, sweep)
                bar.update(1)

            log = simulate_log(config, num_frames, rng, on_sweep=on_sweep)
            assert log.log_id == log_id
            write_log(tmp, log, sweeps=False)
            shutil.rmtree(final, ignore_errors=True)
            tmp.rename(final)
            manifest["logs"][log_id] = k
            _write_json_atomic(manifest_path, manifest)
            log_dirs.append(final)
    finally:
        bar.close()
        if partial_root.is_dir() and not any(partial_root.iterdir()):
            partial_root.rmdir()
    return log_dirs


def _write_json_atomic(path: Path, data: dict) -> None:
    write_text(path, json.dumps(data, indent=2))
