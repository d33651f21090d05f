"""The ground of the readers that follow the reference's extractors (nuScenes, TruckScenes, ZOD), rebuilt as
those extractors make it: linefit with the reference's per-dataset file (on its 8 threads) run on the points
the reference holds, plus its low-point rules, against our files' ``ground_mask`` on simulated dataroots."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import h5py
import numpy as np
import pytest

from deltaflow.data import schema

pytest.importorskip("linefit")


def _reference_linefit(params: str, tmp_path: Path):
    """The reference's ``ground_seg(conf/others/<params>.toml)``: our file of its values, on its 8 threads."""
    from linefit import ground_seg

    text = (resources.files("deltaflow.data.ground") / "linefit_params" / f"{params}.toml").read_text()
    path = tmp_path / f"{params}-8-threads.toml"
    path.write_text(text.replace("n_threads = 1", "n_threads = 8"))
    seg = ground_seg(str(path))
    return lambda points: seg.run(np.ascontiguousarray(points[:, :3])).astype(bool)


def _frames(h5_dir: Path):
    files = sorted(h5_dir.rglob("*.h5"))
    assert files
    for f in files:
        with h5py.File(f, "r") as h5:
            for key, g in h5.items():
                if isinstance(g, h5py.Group):
                    yield key, g[schema.LIDAR][:], g[schema.GROUND_MASK][:]


def _agree(ours: np.ndarray, reference: np.ndarray, where: str) -> None:
    # The reference's 8 threads race: a frame's mask may move by a few points from run to run.
    assert (ours != reference).sum() <= max(3, 1e-4 * len(ours)), f"{where}: {(ours != reference).sum()} points differ"


def test_truckscenes_ground_is_the_references(tmp_path):
    from deltaflow.data.truckscenes.preprocess import preprocess_truckscenes
    from deltaflow.sim.truckscenes_writer import simulate_truckscenes

    root, _ = simulate_truckscenes(tmp_path / "root", 1, 6, seed=2, progress=False)
    assert preprocess_truckscenes(root, tmp_path / "h5", "v1.0-mini", progress=False).ok
    linefit = _reference_linefit("truckscenes", tmp_path)
    n = 0
    for key, lidar, ground in _frames(tmp_path / "h5"):
        # extract_truckscenes.py: linefit on the merged ego-frame points, or z < 0.2 m
        _agree(ground, linefit(lidar) | (lidar[:, 2] < 0.2), key)
        n += 1
    assert n == 6


def test_zod_ground_is_the_references(tmp_path):
    from deltaflow.data.zod.preprocess import preprocess_zod
    from deltaflow.sim.zod_writer import simulate_zod

    root, _ = simulate_zod(tmp_path / "root", 1, 8, seed=3, progress=False)
    assert preprocess_zod(root, tmp_path / "h5", "mini", progress=False).ok
    linefit = _reference_linefit("zod", tmp_path)
    frames = list(_frames(tmp_path / "h5"))
    for key, lidar, ground in frames:     # extract_zod.py: linefit on the VLS-128's LiDAR-frame points
        _agree(ground, linefit(lidar), key)
        assert 0.2 < ground.mean() < 0.9
    assert len(frames) >= 2


def test_nuscenes_ground_is_the_references(tmp_path):
    """extract_nus.py: linefit on the LIDAR_TOP-frame points of the file (float32), or z < −1.82 m there.
    Our files hold ego-frame points: the sensor-frame rows are read again from the raw sweep files."""
    from deltaflow.data.nuscenes.flow import ego_return_mask
    from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes
    from deltaflow.data.nuscenes.tables import NuScenesTables, read_pcd_bin, sensor_to_ego
    from deltaflow.sim.nuscenes_writer import simulate_nuscenes

    root, _ = simulate_nuscenes(tmp_path / "root", 1, 11, seed=1, progress=False)
    assert preprocess_nuscenes(root, tmp_path / "h5", "v1.0-mini", progress=False).ok
    sweeps = {s.timestamp_us: s for scene in NuScenesTables(root, "v1.0-mini").lidar_sweeps().values() for s in scene}
    linefit = _reference_linefit("nuscenes", tmp_path)
    n = 0
    for key, lidar, ground in _frames(tmp_path / "h5"):
        s = sweeps[int(key)]
        rows = read_pcd_bin(s.path)[:, :3]                                    # the sensor frame, float32
        kept = ~ego_return_mask(sensor_to_ego(rows, s.ego_SE3_sensor), s.ego_SE3_sensor)
        sensor = rows[kept]
        assert len(sensor) == len(lidar)
        _agree(ground, linefit(sensor.astype(np.float64)) | (sensor[:, 2] < -1.82), key)
        n += 1
    assert n >= 4


def test_the_deltaflow_rule_is_kept_on_request(tmp_path):
    """``ground_rule="deltaflow"``: linefit's default parameters on the ego-frame points placed at their RANSAC
    plane (the other sources' rule), without the low-point rule; recorded in ``gt_options``."""
    import json

    from deltaflow.data.ground.fit import ground_mask
    from deltaflow.data.nuscenes.flow import NuScenesGTOptions
    from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes
    from deltaflow.sim.nuscenes_writer import simulate_nuscenes

    root, _ = simulate_nuscenes(tmp_path / "root", 1, 11, seed=1, progress=False)
    options = NuScenesGTOptions(ground_rule="deltaflow")
    assert preprocess_nuscenes(root, tmp_path / "h5", "v1.0-mini", progress=False, options=options).ok
    for key, lidar, ground in _frames(tmp_path / "h5"):
        _agree(ground, ground_mask(lidar.astype(np.float64), "linefit")[0], key)
    with h5py.File(next((tmp_path / "h5").rglob("*.h5")), "r") as h5:
        assert json.loads(h5.attrs[schema.ATTR_GT_OPTIONS])["ground_rule"] == "deltaflow"
