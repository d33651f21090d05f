"""linefit as we run it (one thread, parameters from deltaflow/data/ground/linefit_params) against the binding
run as the reference runs it: its default constructor, and the reference's per-dataset files on 8 threads.
The same ground points on simulated and real scans, every run, and nothing printed."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from deltaflow.data.ground.fit import LINEFIT_GROUND_DEPTH_M, fit_ground_plane
from deltaflow.data.ground.linefit_segmenter import LINEFIT_PARAMS, linefit_ground

pytest.importorskip("linefit")

AV2_LIDAR = Path(__file__).resolve().parents[3] / "shared" / "data" / "av2_sample" / "sensor" / "val"


def _at_linefit_height(points: np.ndarray, depth_m: float = LINEFIT_GROUND_DEPTH_M) -> np.ndarray:
    """The frame as ``ground_mask_linefit`` hands it over: its RANSAC plane ``depth_m`` under the origin."""
    plane = fit_ground_plane(points)
    shifted = np.array(points, dtype=np.float64)
    shifted[:, 2] -= -plane[3] / plane[2] + depth_m
    return shifted


def _simulated_scans() -> list[np.ndarray]:
    from deltaflow.sim.presets import get_preset
    from deltaflow.sim.simulate import log_rng, simulate_log

    log = simulate_log(get_preset("hdl64"), 2, log_rng(3, 0))
    return [s.points_ego.astype(np.float64) for s in log.sweeps]


def _real_scans() -> list[np.ndarray]:
    files = sorted(AV2_LIDAR.glob("*/sensors/lidar/*.feather"))[:2]
    if not files:
        pytest.skip(f"real AV2 sweeps not found under {AV2_LIDAR} (../shared is absent)")
    import pyarrow.feather as feather

    return [feather.read_table(f, columns=["x", "y", "z"]).to_pandas().to_numpy(np.float64) for f in files]


def _same_as(ours: np.ndarray, theirs: list[np.ndarray]) -> None:
    """``theirs``: two runs of the 8-thread binding, which may race: compare where it agrees with itself."""
    if np.array_equal(*theirs):
        assert np.array_equal(ours, theirs[0])
    else:
        assert (ours != theirs[0]).sum() <= 2 * (theirs[0] != theirs[1]).sum()


@pytest.mark.parametrize("scans", [_simulated_scans, _real_scans], ids=["simulated-hdl64", "real-av2"])
def test_default_parameters_are_the_default_constructors(scans, capfd):
    from linefit import ground_seg

    default = ground_seg()
    for points in scans():
        p = _at_linefit_height(points)
        ours = linefit_ground(p)
        assert ours.dtype == bool and ours.shape == (len(p),)
        assert np.array_equal(ours, linefit_ground(p))                     # one thread: the same every run
        _same_as(ours, [default.run(p).astype(bool) for _ in range(2)])
        assert 0 < ours.sum() < len(p)
    assert "Parameters loaded" not in capfd.readouterr().out   # the binding's print on reading a file


@pytest.mark.parametrize("params,height", [("nuscenes", 1.85), ("truckscenes", 0.0), ("zod", 2.1)])
def test_dataset_parameters_are_the_references_on_one_thread(params, height, tmp_path, capfd):
    """Each file with the reference's 8 threads gives the same masks (on a scan whose ground lies the file's
    sensor height under the origin)."""
    from linefit import ground_seg

    text = (resources.files("deltaflow.data.ground") / "linefit_params" / f"{params}.toml").read_text()
    assert "n_threads = 1" in text and f"height = {height:g}" in text
    eight = tmp_path / f"{params}.toml"
    eight.write_text(text.replace("n_threads = 1", "n_threads = 8"))
    reference = ground_seg(str(eight))
    for points in _simulated_scans():
        p = _at_linefit_height(points, height)
        ours = linefit_ground(p, params)
        _same_as(ours, [reference.run(p).astype(bool) for _ in range(2)])
        assert 0.2 * len(p) < ours.sum() < len(p)
    capfd.readouterr()


def test_a_flat_plane_is_ground_within_linefits_range():
    """Hand-made: a flat plane 1.73 m under the origin is ground out to r_max 50 m (from 2 m, where every
    bin holds points), nothing under r_min 0.5 m or beyond 50 m is; the plane 0.5 m higher is not ground
    (more than max_start_height 0.2 m above −height, −1.68 m)."""
    rng = np.random.default_rng(0)
    r, az = rng.uniform(0.1, 70.0, 20000), rng.uniform(-np.pi, np.pi, 20000)
    flat = np.stack([r * np.cos(az), r * np.sin(az), np.full_like(r, -LINEFIT_GROUND_DEPTH_M)], axis=1)
    mask = linefit_ground(flat)
    assert mask[(r > 2.0) & (r < 49.9)].all() and not mask[(r < 0.45) | (r > 50.1)].any()
    assert not linefit_ground(flat + [0.0, 0.0, 0.5]).any()


def test_unknown_parameters_are_named():
    with pytest.raises(ValueError, match=r"linefit parameters must be one of default, nuscenes, truckscenes, zod"):
        linefit_ground(np.zeros((4, 3)), "kitti")
    assert LINEFIT_PARAMS[0] == "default"
