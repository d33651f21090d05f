"""Small simulated Waymo segments (a 32 × 900 TOP unit, the tiny street) and the official judge's output."""
from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

import numpy as np
import pytest

from deltaflow.sim.config import LidarConfig, LidarUnitConfig
from deltaflow.sim.presets import get_preset
from deltaflow.sim.simulate import render_log
from deltaflow.sim.streets import generate_street_scene
from deltaflow.sim.waymo_writer import straight_line_agents, truth_log, write_segment

REPO = Path(__file__).resolve().parents[3]
WAYMO_PYTHON = REPO / ".venv-waymo" / "bin" / "python"
JUDGE = Path(__file__).with_name("official_judge.py")
NUM_FRAMES = 4


def small_config():
    cfg = get_preset("tiny")
    cfg.lidar = LidarConfig(units=[LidarUnitConfig(
        name="top_lidar", elevations_deg=(2.4 - 20.0 * np.linspace(0.0, 1.0, 32) ** 1.4).round(4).tolist(),
        azimuth_step_deg=0.4, translation_m=(1.43, 0.0, 2.184), rpy_deg=(0.3, -0.4, -0.6))], max_range_m=75.0)
    return cfg


def make_log(seed: int, straight: bool):
    cfg = small_config()
    rng = np.random.default_rng(seed)
    scene = generate_street_scene(cfg.scene, NUM_FRAMES, rng)
    if straight:
        scene = straight_line_agents(scene)  # Waymo's backward label = the forward motion
    return render_log(scene, cfg.lidar, NUM_FRAMES, rng, log_id=f"sim-{seed}-{'cv' if straight else 'any'}")


@dataclasses.dataclass
class Segment:
    log: object        # SimulatedLog as the simulator made it
    truth: object      # the log as the files hold it (TOP returns at their pixels, range-image order)
    path: Path
    maps: Path


def _segment(tmp_path_factory, seed, straight) -> Segment:
    log = make_log(seed, straight)
    out = tmp_path_factory.mktemp("waymo")
    path = write_segment(out, log)
    return Segment(log, truth_log(log)[0], path, out / "maps")


@pytest.fixture(scope="session")
def straight_segment(tmp_path_factory) -> Segment:
    return _segment(tmp_path_factory, 5, True)


@pytest.fixture(scope="session")
def any_segment(tmp_path_factory) -> Segment:
    return _segment(tmp_path_factory, 6, False)


def official_parse(path: Path, out: Path) -> dict:
    if not WAYMO_PYTHON.is_file():
        pytest.skip(f"{WAYMO_PYTHON} absent: the official waymo_open_dataset classes live in their own venv "
                    f"(protobuf<4.22); build it with setup.sh")
    subprocess.run([str(WAYMO_PYTHON), str(JUDGE), str(path), str(out)], check=True, timeout=120)
    return dict(np.load(out))


@pytest.fixture(scope="session")
def straight_official(straight_segment, tmp_path_factory) -> dict:
    return official_parse(straight_segment.path, tmp_path_factory.mktemp("judge") / "official.npz")


@pytest.fixture(scope="session")
def any_official(any_segment, tmp_path_factory) -> dict:
    return official_parse(any_segment.path, tmp_path_factory.mktemp("judge") / "official.npz")


@pytest.fixture(scope="session")
def any_segment_v2(any_segment, tmp_path_factory) -> Path:
    """The same log as ``any_segment`` in the v2 Parquet layout; returns the v2 root."""
    from deltaflow.sim.waymo_writer import write_segment_v2

    root = tmp_path_factory.mktemp("waymo_v2")
    write_segment_v2(root, any_segment.log)
    return root


def official_parse_v2(root: Path, context: str, out: Path) -> dict:
    if not WAYMO_PYTHON.is_file():
        pytest.skip(f"{WAYMO_PYTHON} absent: the official waymo_open_dataset classes live in their own venv; "
                    f"build it with setup.sh")
    subprocess.run([str(WAYMO_PYTHON), str(JUDGE.with_name("official_judge_v2.py")), str(root), context, str(out)],
                   check=True, timeout=120)
    return dict(np.load(out))
