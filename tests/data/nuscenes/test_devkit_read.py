"""nuscenes-devkit (in .venv-nuscenes) reads our simulated dataroots: its tables, boxes and point
clouds equal the simulator's, and our reader returns what the devkit returns."""
import numpy as np
import pytest

from deltaflow.data.nuscenes.flow import box_pose_at
from deltaflow.data.nuscenes.splits import scene_names
from deltaflow.data.nuscenes.tables import NuScenesTables, read_pcd_bin
from deltaflow.geometry import inverse_se3
from deltaflow.sim.nuscenes_writer import render_sweeps, simulate_nuscenes, write_dataroot
from deltaflow.sim.scene_tables import SIM_TO_NUSCENES, token
from tests.data.nuscenes.helpers import devkit_dump, rigid_street

SWEEPS = 21


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nus_devkit")
    root, logs = simulate_nuscenes(tmp / "root", 2, SWEEPS, seed=2, progress=False)
    return root, logs, devkit_dump(root, "v1.0-mini", tmp / "dump.npz")


def test_devkit_loads_every_scene_and_sweep(street):
    root, logs, dump = street
    assert [log.log_id for log in logs] == ["scene-0061", "scene-0103"]      # a mini train and a mini val scene
    for log in logs:
        assert int(dump[f"{log.log_id}/num_sweeps"]) == SWEEPS
        stamps = np.array([int(dump[f"{log.log_id}/sd{i}/timestamp"]) for i in range(SWEEPS)])
        assert (np.diff(stamps) == 50_000).all()
        keys = [bool(dump[f"{log.log_id}/sd{i}/is_key_frame"]) for i in range(SWEEPS)]
        assert keys == [i % 10 == 0 for i in range(SWEEPS)]


def test_devkit_points_equal_the_simulator_and_our_reader(street):
    root, logs, dump = street
    tables = NuScenesTables(root, "v1.0-mini")
    sweeps = tables.lidar_sweeps()
    for log in logs:
        ours = sweeps[tables.scene(log.log_id)["token"]]
        for i in (0, 1, 10, SWEEPS - 1):
            pts = dump[f"{log.log_id}/sd{i}/points"]                          # (4, N): x, y, z, intensity
            np.testing.assert_array_equal(pts[:3].T, log.points_sensor[i])
            np.testing.assert_array_equal(pts[3], log.sweeps[i].intensity.astype(np.float32))
            rows = read_pcd_bin(ours[i].path)
            np.testing.assert_array_equal(rows[:, :4], pts.T)
            np.testing.assert_array_equal(rows[:, 4], log.sweeps[i].laser_number)   # ring index
            np.testing.assert_allclose(ours[i].world_SE3_ego, log.city_SE3_ego[i], atol=1e-9)


def test_devkit_keyframe_boxes_equal_the_simulator_and_our_reader(street):
    root, logs, dump = street
    tables = NuScenesTables(root, "v1.0-mini")
    sweeps = tables.lidar_sweeps()
    checked = 0
    for log in logs:
        ours = sweeps[tables.scene(log.log_id)["token"]]
        sensor_SE3_ego = inverse_se3(log.units[0].ego_SE3_sensor)
        for k in (0, 10, 20):
            p = f"{log.log_id}/sd{k}/sensor_boxes/"
            inst = list(dump[p + "instance"])
            poses, lwh = log.agent_boxes(k)
            counts = log.num_interior_points(k)
            annotated = [a for a, ag in enumerate(log.scene.agents) if ag.category in SIM_TO_NUSCENES and counts[a]]
            assert sorted(inst) == sorted(token(log.log_id, "instance", a) for a in annotated)
            our_boxes = {b.instance_token: b for b in tables.boxes(ours[k].sample_token)}
            E_inv = inverse_se3(ours[k].world_SE3_ego)
            for a in annotated:
                j = inst.index(token(log.log_id, "instance", a))
                truth = sensor_SE3_ego @ poses[a]
                np.testing.assert_allclose(dump[p + "center"][j], truth[:3, 3], atol=1e-9)
                np.testing.assert_allclose(dump[p + "rotation"][j], truth[:3, :3], atol=1e-9)
                np.testing.assert_allclose(dump[p + "wlh"][j], lwh[a][[1, 0, 2]], atol=1e-12)
                assert dump[p + "name"][j] == SIM_TO_NUSCENES[log.scene.agents[a].category][0]
                mine = our_boxes[inst[j]]
                np.testing.assert_allclose(sensor_SE3_ego @ E_inv @ mine.world_SE3_box, truth, atol=1e-9)
                np.testing.assert_allclose(mine.size_lwh, lwh[a], atol=1e-12)
                checked += 1
    assert checked > 20


def test_boxes_between_keyframes_devkit_chord_and_our_screw_motion(tmp_path):
    """The devkit's ``get_boxes`` at a sweep between keyframes interpolates the centre linearly: on a
    turn it cuts the chord. Our screw motion lands on the simulator's box on every agent; on straight
    motions both agree."""
    scene, lidar = rigid_street(1.0)
    log = render_sweeps(scene, lidar, SWEEPS, np.random.default_rng(3), "scene-0103")
    root = write_dataroot(tmp_path / "root", "v1.0-mini", [log])
    dump = devkit_dump(root, "v1.0-mini", tmp_path / "dump.npz")
    tables = NuScenesTables(root, "v1.0-mini")
    ours = tables.lidar_sweeps()[tables.scene("scene-0103")["token"]]
    boxes0 = {b.instance_token: b for b in tables.boxes(ours[0].sample_token)}
    i = 4                                                     # 0.2 s after keyframe 0
    poses, _ = log.agent_boxes(i)
    p = f"scene-0103/sd{i}/global_boxes/"
    inst = list(dump[p + "instance"])
    chord_error = {}
    for a, agent in enumerate(log.scene.agents):
        inst_token = token("scene-0103", "instance", a)
        if inst_token not in boxes0 or boxes0[inst_token].next_timestamp_us != ours[10].timestamp_us:
            continue                                          # not annotated at both keyframes
        truth = log.city_SE3_ego[i] @ poses[a]
        mine = box_pose_at(boxes0[inst_token], ours[0].timestamp_us, ours[i].timestamp_us)
        np.testing.assert_allclose(mine, truth, atol=1e-6)
        devkit_centre = dump[p + "center"][inst.index(inst_token)]
        chord_error[agent.track_uuid] = float(np.linalg.norm(devkit_centre - truth[:3, 3]))
    assert chord_error["car-ahead"] < 1e-6 and chord_error["bicyclist"] < 1e-6
    assert chord_error["moto-turning"] > 0.01                 # 9 m/s at −0.2 rad/s: the chord is centimetres off


def test_our_official_splits_are_the_devkits(street):
    _, _, dump = street
    assert scene_names("v1.0-trainval", "train") == list(dump["splits/train"])
    assert scene_names("v1.0-trainval", "val") == list(dump["splits/val"])
    assert scene_names("v1.0-mini", "train") == list(dump["splits/mini_train"])
    assert scene_names("v1.0-mini", "val") == list(dump["splits/mini_val"])
    assert not set(dump["splits/train"]) & set(dump["splits/val"])
