"""Simulating the scenes of a nuScenes-schema dataroot (``nuscenes_writer``, ``truckscenes_writer``): the
checks and rig of a request, official scene names, the scenes' start times and the loop over scenes.
The tables themselves: :mod:`deltaflow.sim.scene_tables`."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from deltaflow.sim.config import SimConfig
from deltaflow.sim.simulate import log_rng


def scene_sim_config(check_version: Callable[[str], str], version: str, num_scenes: int, preset: str | SimConfig,
                     sim_config: Callable[[SimConfig, float], SimConfig], azimuth_step_deg: float) -> SimConfig:
    """The request checked (``version`` by the dataset's ``check_version``, at least one scene), and
    ``preset`` (a name or a config) with the dataset's rig (``sim_config``)."""
    from deltaflow.sim.presets import get_preset

    check_version(version)
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be ≥ 1, got {num_scenes}")
    return sim_config(get_preset(preset) if isinstance(preset, str) else preset, azimuth_step_deg)


def alternate_scene_names(scene_names: Callable[[str, str], list[str]], version: str, num_scenes: int) -> list[str]:
    """Official names (``scene_names(version, split)``), train and val alternately (so even two scenes
    fill both splits)."""
    train, val = scene_names(version, "train"), scene_names(version, "val")
    out = []
    for k in range(num_scenes):
        pool, j = (train, k // 2) if k % 2 == 0 else (val, k // 2)
        if j >= len(pool):
            raise ValueError(f"{version} has only {len(train)} train and {len(val)} val scenes; asked for {num_scenes}")
        out.append(pool[j])
    return out


def scene_start_us(t0_us: int, seed: int, k: int) -> int:
    """Scene ``k``'s first timestamp: the dataset's epoch plus a seeded whole-second offset."""
    return t0_us + int(np.random.default_rng([int(seed), k]).integers(0, 10**6)) * 1_000_000


def write_scenes(root: str | Path, version: str, logs: list, seed: int, check_version: Callable[[str], str],
                 tables, t0_us: int) -> Path:
    """Write simulated logs (``log.log_id`` = the scene name) into ``tables`` (a ``SceneTables`` whose
    ``add_scene(root, k, log, start_us)`` writes log ``k``'s sweep files) as the dataroot ``root``: the
    sweep files first, the tables last, so a dataroot whose tables exist is complete. Scene ``k``
    starts ``scene_start_us(t0_us, seed, k)``."""
    check_version(version)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"{root}: output path exists and is not a directory")
    for k, log in enumerate(logs):
        tables.add_scene(root, k, log, scene_start_us(t0_us, seed, k))
    tables.write(root, version)
    return root


def simulate_logs(simulate_sweeps: Callable, config, names: list[str], num_sweeps: int, seed: int, desc: str,
                  progress: bool) -> list:
    """``simulate_sweeps`` once per scene name (log ``k`` from ``log_rng(seed, k)``), one bar for all sweeps."""
    logs = []
    with tqdm(total=len(names) * num_sweeps, desc=desc, unit="sweep", disable=not progress) as bar:
        for k, name in enumerate(names):
            logs.append(simulate_sweeps(config, num_sweeps, log_rng(seed, k), log_id=name,
                                        on_sweep=lambda _i: bar.update(1)))
    return logs
