"""Shared by the nuScenes (and TruckScenes) tests: the devkit run in its own venv, a dataroot copied
to break, a hand-built street of rigid constant-twist motions, and the labels the simulator's ground
truth implies."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.nuscenes.categories import av2_category
from deltaflow.sim import trajectory as tj
from deltaflow.sim.config import SimConfig
from deltaflow.sim.nuscenes_writer import KEYFRAME_EVERY, TimedLog, nuscenes_sim_config
from deltaflow.sim.scene_tables import SIM_TO_NUSCENES
from deltaflow.sim.scene import Agent, SurfaceProps
from deltaflow.sim.trajectory import TRAJECTORY_DT_S
from tests.sim import helpers as sim_helpers

REPO = Path(__file__).resolve().parents[3]
DEVKIT_PYTHON = REPO / ".venv-nuscenes" / "bin" / "python"
DUMP_SCRIPT = Path(__file__).with_name("devkit_dump.py")


def devkit_dump(dataroot: Path, version: str, out: Path) -> dict[str, np.ndarray]:
    """What nuscenes-devkit reads from ``dataroot`` (see devkit_dump.py); skips without .venv-nuscenes."""
    if not DEVKIT_PYTHON.is_file():
        pytest.skip(f"{DEVKIT_PYTHON} not found: the devkit comparison needs the separate venv that setup.sh builds "
                    f"(python3 -m venv .venv-nuscenes && .venv-nuscenes/bin/pip install 'numpy<2' nuscenes-devkit==1.2.0)")
    run = subprocess.run([str(DEVKIT_PYTHON), str(DUMP_SCRIPT), str(dataroot), version, str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"nuscenes-devkit failed on {dataroot}:\n{run.stderr[-3000:]}"
    with np.load(out) as d:
        return {k: d[k] for k in d.files}


def turning(duration_s: float, xy0, yaw: float, speed: float, yaw_rate: float) -> tj.Trajectory:
    times = tj.clock(duration_s)
    return tj.integrate(times, xy0, yaw, tj.constant(times, speed), tj.constant(times, yaw_rate))


def _agent(uuid, category, lwh, shape, traj, clearance=0.2, refl=60.0):
    return Agent(track_uuid=uuid, category=category, size_lwh=np.array(lwh, dtype=float), shape=shape,
                 clearance_m=clearance, trajectory=traj, surface=SurfaceProps(refl))


def rigid_street(duration_s: float):
    """Every motion here has constant speed and turn rate (the ego turns too): the screw motion between
    two keyframe boxes is then the exact motion at every sweep time, so labels equal the ground truth."""
    d = duration_s
    agents = [
        sim_helpers.car("car-ahead", sim_helpers.straight(d, (15.0, 3.5), 0.0, 10.0)),
        sim_helpers.car("car-turning", turning(d, (30.0, -8.0), 0.0, 8.0, 0.3)),
        sim_helpers.car("car-oncoming", sim_helpers.straight(d, (45.0, 7.0), np.pi, 9.0)),
        sim_helpers.car("car-parked", sim_helpers.straight(d, (20.0, -5.0), 0.0, 0.0)),
        _agent("ped-crossing", "PEDESTRIAN", (0.55, 0.55, 1.75), "cylinder",
               sim_helpers.straight(d, (12.0, 9.0), -0.5 * np.pi, 1.4), clearance=0.15, refl=30.0),
        _agent("bicyclist", "BICYCLIST", (1.8, 0.65, 1.7), "box", sim_helpers.straight(d, (8.0, -9.0), 0.0, 5.0)),
        _agent("moto-turning", "MOTORCYCLIST", (2.2, 0.85, 1.6), "box", turning(d, (-15.0, 4.0), 0.0, 9.0, -0.2)),
        _agent("ped-far", "PEDESTRIAN", (0.5, 0.5, 1.7), "cylinder", sim_helpers.straight(d, (-62.0, -10.0), 0.0, 0.0),
               clearance=0.15, refl=30.0),
        _agent("bollard", "BOLLARD", (0.25, 0.25, 0.9), "cylinder", sim_helpers.straight(d, (6.0, -6.5), 0.0, 0.0),
               clearance=0.12, refl=120.0),
    ]
    walls = [((20.0, 14.0, 1.5), 0.0, (45.0, 0.2, 1.5)), ((20.0, -14.0, 1.5), 0.0, (45.0, 0.2, 1.5))]
    scene = sim_helpers.scene(agents, turning(d, (0.0, 0.0), 0.0, 7.0, 0.05), walls=walls)
    base_lidar, _ = sim_helpers.lidar(noise=0.02, dropout=0.02)
    return scene, nuscenes_sim_config(SimConfig(lidar=base_lidar)).lidar


def expected_labels(log: TimedLog, frames: list[int], k: int) -> dict[str, np.ndarray]:
    """Ground truth of 10 Hz frame ``k`` (``frames``: the 20 Hz sweep index of each 10 Hz frame; frame k
    a keyframe): the simulator's analytic flow, the category our map gives each annotated agent's
    class, and flow_is_valid = False exactly on agents whose box is annotated here with ≤ 5 points or
    whose track has no later annotation."""
    sub = log.subset(frames)
    truth = sub.analytic_flow(k)
    sweep = frames[k]
    assert sweep % KEYFRAME_EVERY == 0
    keyframes = list(range(0, len(log.sweeps), KEYFRAME_EVERY))
    counts = {kf: log.num_interior_points(kf) for kf in keyframes}
    category = np.zeros(len(truth["flow"]), dtype=np.uint8)
    valid = np.ones(len(truth["flow"]), dtype=bool)
    for a, agent in enumerate(log.scene.agents):
        mine = truth["instance"] == a + 1
        if agent.category not in SIM_TO_NUSCENES or counts[sweep][a] == 0:
            continue
        category[mine] = CATEGORY_TO_INDEX[av2_category(*SIM_TO_NUSCENES[agent.category])]
        later = any(counts[kf][a] > 0 for kf in keyframes if kf > sweep)
        if not later or counts[sweep][a] <= 5:
            valid[mine] = False
    return {"flow": truth["flow"], "category": category, "valid": valid, "instance": truth["instance"]}


def rigid_agents(log: TimedLog, sweep: int) -> set[int]:
    """Agents (1-based ids) whose speed and turn rate stay constant from keyframe ``sweep`` to their next
    annotated keyframe: there the screw motion between the two boxes is the true motion."""
    keyframes = [kf for kf in range(sweep + KEYFRAME_EVERY, len(log.sweeps), KEYFRAME_EVERY)]
    counts = {kf: log.num_interior_points(kf) for kf in keyframes}
    out = set()
    for a, agent in enumerate(log.scene.agents):
        later = [kf for kf in keyframes if counts[kf][a] > 0]
        if not later:
            continue
        i0 = int(round(log.time_s(sweep) / TRAJECTORY_DT_S))
        i1 = int(round(log.time_s(later[0]) / TRAJECTORY_DT_S))
        step = np.linalg.norm(np.diff(agent.trajectory.xy[i0:i1 + 1], axis=0), axis=1)
        turn = np.diff(agent.trajectory.yaw[i0:i1 + 1])
        if np.ptp(step) < 1e-9 and np.ptp(turn) < 1e-12:
            out.add(a + 1)
    return out


def run_preprocess(capsys, source: str, *argv) -> tuple[int, str, str]:
    """``deltaflow preprocess SOURCE ARGV… --no-progress``: (exit code, stdout, stderr)."""
    from deltaflow.cli.main import main

    code = main(["preprocess", source, *map(str, argv), "--no-progress"])
    out, err = capsys.readouterr()
    return code, out, err


def copy_root(src: Path, dst: Path) -> Path:
    """Tables copied (to edit), point files linked (cheap; unlink one to break it)."""
    for dirpath, _, files in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            if f.endswith(".json"):
                shutil.copyfile(Path(dirpath) / f, dst / rel / f)
            else:
                os.symlink(Path(dirpath) / f, dst / rel / f)
    return dst
