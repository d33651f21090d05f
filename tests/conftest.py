"""Shared test fixtures. Real data and reference fixtures are read from ../shared (never copied)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest


def pytest_configure(config):
    # Under pytest-xdist every worker is its own process: give each one intra-op thread so that
    # N workers do not oversubscribe the cores (OpenMP spin-waiting makes ops ~10x slower then).
    # Tests that need more threads (thread-count correctness) set them explicitly.
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DELTAFLOW_SHARED", REPO.parent / "shared"))
AV2_SAMPLE = SHARED / "data" / "av2_sample"
FIXTURES = SHARED / "fixtures"


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found: these tests need ../shared beside the clone (or DELTAFLOW_SHARED)")
    return path


@pytest.fixture(scope="session")
def av2_sample() -> Path:
    return _require(AV2_SAMPLE)


@pytest.fixture(scope="session")
def reference_frame(av2_sample):
    import numpy as np

    return dict(np.load(_require(av2_sample / "reference_frame.npz")))


@pytest.fixture(scope="session")
def real_recordings() -> Path:
    """Real Ouster and Velodyne recordings (../shared/data/real; its README says what and whence)."""
    return _require(SHARED / "data" / "real")


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return _require(FIXTURES)


@pytest.fixture
def simulated_training_data(tmp_path) -> Path:
    """One tiny simulated log (5 sweeps, seed 3), preprocessed: returns the data root whose ``train``
    split holds it, for end-to-end ``deltaflow train`` tests."""
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset

    simulate_dataset(tmp_path / "raw", num_logs=1, num_frames=5, seed=3, preset="tiny", progress=False)
    assert preprocess_av2(tmp_path / "raw", tmp_path / "data" / "train", progress=False).ok
    return tmp_path / "data"
