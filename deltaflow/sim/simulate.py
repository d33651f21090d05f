"""Top level: simulate logs in memory (with their analytic ground truth) and write them as AV2 logs.

``simulate_dataset`` is the public API (the CLI and ``deltaflow demo`` call it); ``simulate_log``
returns a :class:`SimulatedLog` that also knows, for every return, which object it hit, so tests can
compare the official loader's flow with the simulator's own.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from deltaflow.atomic_write import write_text
from deltaflow.sim.config import FRAME_INTERVAL_NS, LidarConfig, SimConfig
from deltaflow.sim.lidar import LidarUnit, SweepReturns, cast_sweep
from deltaflow.sim.randomise import DomainRandomisation
from deltaflow.sim.scene import Scene
from deltaflow.sim.simulated_log import SimulatedLog
from deltaflow.sim.streets import generate_street_scene, make_uuid

_TIMESTAMP_BASE_NS = 315_960_000_000_000_000   # AV2-like epoch; each log starts at a seeded offset
MANIFEST_NAME = "simulation.json"
_PARTIAL_DIR = ".partial"                      # logs are built here, then renamed into place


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


def randomise_rng(seed: int, log_index: int) -> np.random.Generator:
    """The stream of log k's domain-randomisation draw, apart from its world's stream."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(log_index), 0x5EED]))


def simulate_dataset(out_dir: str | Path, num_logs: int, num_frames: int, seed: int = 0,
                     preset: str | SimConfig = "av2", motion_distortion: bool | None = None,
                     progress: bool = True, randomise: DomainRandomisation | None = None) -> list[Path]:
    """Write ``num_logs`` simulated logs as ``out_dir/<log_id>/`` in the raw AV2 sensor layout.

    Sweeps are 10 Hz (``FRAME_INTERVAL_NS`` = 100 ms apart). Resumable: a log directory appears only
    once complete (built under ``out_dir/.partial`` and renamed), and logs already present are kept.
    ``out_dir/simulation.json`` records the arguments; resuming with different ones is an error.
    ``motion_distortion`` (None = the preset's setting) switches the rolling shutter on or off.
    ``randomise``: each log gets its own sensor and traffic drawn around the preset
    (:class:`deltaflow.sim.randomise.DomainRandomisation`; the manifest records each log's draw).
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
        "randomise": None if randomise is None else randomise.model_dump(mode="json"),
        "logs": {},
    }
    manifest_path = out_dir / MANIFEST_NAME
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        for key in ("seed", "num_frames", "config", "randomise"):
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

            log_config = config if randomise is None else randomise.draw(config, randomise_rng(seed, k))
            log = simulate_log(log_config, num_frames, rng, on_sweep=on_sweep)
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
