"""The simulated logs read with the official av2 (and bucketed_scene_flow_eval) loaders.

The av2 SceneFlowDataloader derives GT flow from our cuboids (boxes grown by 0.2 m in length and
width, points inside follow the box's rigid motion, the rest the float32 ego motion). The scene
generator keeps every footprint ≥ 0.5 m from any other object and lifts agents 0.12–0.3 m off the
ground with cuboids 5 cm larger than the shape, so no grown box holds a return of something else:
the comparison is over every point, not a filtered subset.
"""

import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.sim import simulate_dataset
from deltaflow.sim.presets import get_preset
from deltaflow.sim.simulate import log_rng, simulate_log

av2_loader = pytest.importorskip("av2.torch.data_loaders.scene_flow")

SEED, FRAMES = 3, 4


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    dirs = simulate_dataset(root / "simav2" / "sensor" / "val", 1, FRAMES, seed=SEED, preset="tiny", progress=False)
    log = simulate_log(get_preset("tiny"), FRAMES, log_rng(SEED, 0))          # the same log, in memory
    loader = av2_loader.SceneFlowDataloader(str(root), "simav2", "val")
    return root, dirs[0], log, loader


def test_official_scene_flow_equals_analytic_flow(simulated):
    _, log_dir, log, loader = simulated
    assert log_dir.name == log.log_id and len(loader) == FRAMES - 1
    checked_moving = 0
    for i in range(len(loader)):
        sweep0, sweep1, ego1_SE3_ego0, flow = loader[i]
        assert sweep0.sweep_uuid == (log.log_id, int(log.timestamps_ns[i]))
        np.testing.assert_array_equal(sweep0.lidar.as_tensor()[:, :3].numpy(), log.sweeps[i].points_ego)
        truth = log.analytic_flow(i)
        valid = flow.is_valid.numpy()
        # Invalid exactly where the official loader has no box at t+1: agents with no return then.
        empty_next = np.flatnonzero(log.num_interior_points(i + 1) == 0) + 1
        np.testing.assert_array_equal(~valid, np.isin(truth["instance"], empty_next))
        diff = np.abs(flow.flow.numpy() - truth["flow"])[valid]
        # float32 tolerance: the loader composes float32 city poses (city coordinates ≤ a few 100 m here).
        assert diff.max() < 5e-5, f"pair {i}: max |official − analytic| = {diff.max():.2e} m"
        np.testing.assert_array_equal(flow.category_indices.numpy(), truth["category"])
        checked_moving += int(flow.is_dynamic.numpy().sum())
    assert checked_moving > 100                     # the comparison covered moving agents


def test_official_ground_rule_matches_the_simulated_ground(simulated):
    _, _, log, loader = simulated
    sweep0 = loader[0][0]
    is_ground = sweep0.is_ground.numpy()
    ids = log.sweeps[0].object_id
    assert is_ground[ids == 0].all()                # every ground return is ground for the map rule
    city = log.city_SE3_ego[0][:3, :3] @ log.sweeps[0].points_ego.T + log.city_SE3_ego[0][:3, 3:4]
    height = city[2] - log.scene.ground.height(city[:2].T)
    assert not is_ground[(ids != 0) & (height > 0.31)].any()


def test_num_interior_pts_and_annotation_columns(simulated):
    _, log_dir, log, _ = simulated
    from av2.structures.cuboid import CuboidList
    import pyarrow.feather as feather

    table = feather.read_table(log_dir / "annotations.feather")
    assert table.schema.names == ["timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
                                  "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts"]
    df = table.to_pandas()
    assert set(df.category) <= set(CATEGORY_TO_INDEX)
    # Cuboids stand upright in the city frame; in the ego frame they carry the ego's small pitch/roll
    # (real AV2 files write them yaw-only in the ego frame, which is off by that tilt).
    from scipy.spatial.transform import Rotation
    R_ego_obj = Rotation.from_quat(df[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    index = {int(t): i for i, t in enumerate(log.timestamps_ns)}
    R_city_ego = np.stack([log.city_SE3_ego[index[int(t)]][:3, :3] for t in df.timestamp_ns])
    up = np.einsum("nij,njk->nik", R_city_ego, R_ego_obj)[:, :, 2]
    np.testing.assert_allclose(up, np.tile([0.0, 0.0, 1.0], (len(up), 1)), atol=1e-9)
    assert np.abs(df.qx).max() > 0 or np.abs(df.qy).max() > 0       # the ego did pitch/roll
    cuboids = CuboidList.from_feather(log_dir / "annotations.feather")
    pts = {int(t): log.sweeps[i].points_ego.astype(np.float64) for i, t in enumerate(log.timestamps_ns)}
    for c, n in zip(cuboids.cuboids, df.num_interior_pts):
        _, mask = c.compute_interior_points(pts[int(c.timestamp_ns)])   # the official box test
        assert mask.sum() == n
    # Without overlaps, a cuboid holds exactly the returns of its own agent.
    i = 1
    ids = log.sweeps[i].object_id
    counts = np.bincount(ids[(ids >= 1) & (ids <= len(log.scene.agents))], minlength=len(log.scene.agents) + 1)[1:]
    np.testing.assert_array_equal(log.num_interior_points(i), counts)


def test_static_world_with_moving_ego_has_zero_residual(tmp_path):
    cfg = get_preset("tiny")
    cfg.scene = cfg.scene.model_copy(update=dict(
        num_moving_vehicles=0, num_pedestrians=0, num_crossing_pedestrians=0, num_bicyclists=0,
        num_motorcyclists=0, num_wheeled_devices=0, num_parked_vehicles=6, num_static_objects=4,
        ego_speed_mps=(8.0, 8.0), ego_stop_prob=0.0, density_range=(1.0, 1.0)))
    simulate_dataset(tmp_path / "static" / "sensor" / "val", 1, 3, seed=11, preset=cfg, progress=False)
    loader = av2_loader.SceneFlowDataloader(str(tmp_path), "static", "val")
    for i in range(len(loader)):
        sweep0, _, ego1_SE3_ego0, flow = loader[i]
        T = ego1_SE3_ego0.matrix()[0].numpy().astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(T[:3, 3]), 0.8, atol=5e-5)   # 8 m/s for 0.1 s (float32 poses)
        pc = sweep0.lidar.as_tensor()[:, :3].numpy().astype(np.float64)
        rigid = pc @ T[:3, :3].T + T[:3, 3] - pc
        assert (flow.category_indices.numpy() > 0).sum() > 50      # parked cars' boxes were used
        assert np.abs(flow.flow.numpy() - rigid).max() < 1e-4
        assert not flow.is_dynamic.numpy().any()


def test_other_official_readers(simulated):
    _, log_dir, log, _ = simulated
    from av2.map.map_api import ArgoverseStaticMap
    from av2.utils.io import read_city_SE3_ego, read_ego_SE3_sensor, read_lidar_sweep

    poses = read_city_SE3_ego(log_dir)
    for i, t in enumerate(log.timestamps_ns):
        np.testing.assert_allclose(poses[int(t)].transform_matrix, log.city_SE3_ego[i], atol=1e-12)
    sensors = read_ego_SE3_sensor(log_dir)
    np.testing.assert_allclose(sensors["up_lidar"].transform_matrix, log.units[0].ego_SE3_sensor, atol=1e-12)
    xyz = read_lidar_sweep(log_dir / "sensors" / "lidar" / f"{int(log.timestamps_ns[0])}.feather")
    np.testing.assert_array_equal(xyz, log.sweeps[0].points_ego)
    avm = ArgoverseStaticMap.from_map_dir(log_dir / "map", build_raster=True)
    assert len(avm.vector_lane_segments) == 4 and len(avm.vector_drivable_areas) == 1
    xy = log.city_SE3_ego[:, :2, 3]
    np.testing.assert_allclose(avm.raster_ground_height_layer.get_ground_height_at_xy(xy),
                               log.scene.ground.height(xy), atol=0.01)
    assert avm.get_raster_layer_points_boolean(np.c_[xy, np.zeros(len(xy))], "DRIVABLE_AREA").all()


def test_bucketed_scene_flow_eval_reads_the_log(simulated):
    raw = pytest.importorskip("bucketed_scene_flow_eval.datasets.argoverse2.argoverse_raw_data")
    _, log_dir, log, _ = simulated
    seq = raw.ArgoverseRawSequence(log.log_id, log_dir)
    assert len(seq) == FRAMES
    frame, lidar = seq.load(1, 0)
    np.testing.assert_allclose(frame.pc.full_pc.points, log.sweeps[1].points_ego)
    assert lidar.is_ground_points[log.sweeps[1].object_id == 0].all()


@pytest.mark.slow
def test_av2_rig_preset_official_equality(tmp_path):
    """Two 32-beam units (one upside down), the full street: still equal on every valid point."""
    simulate_dataset(tmp_path / "full" / "sensor" / "val", 1, 3, seed=0, preset="av2", progress=False)
    log = simulate_log(get_preset("av2"), 3, log_rng(0, 0))
    loader = av2_loader.SceneFlowDataloader(str(tmp_path), "full", "val")
    dynamic = 0
    for i in range(len(loader)):
        _, _, _, flow = loader[i]
        truth = log.analytic_flow(i)
        valid = flow.is_valid.numpy()
        assert np.abs(flow.flow.numpy() - truth["flow"])[valid].max() < 5e-5
        np.testing.assert_array_equal(flow.category_indices.numpy(), truth["category"])
        dynamic += int(flow.is_dynamic.numpy().sum())
    assert dynamic > 1000
