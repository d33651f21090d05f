"""truckscenes-devkit reads our simulated dataroots, and what `preprocess truckscenes` wrote equals what
the devkit reads: merged ego-frame points, poses, keyframe boxes and their categories, the box flow."""
import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.h5io import open_log
from deltaflow.data.truckscenes.categories import av2_category
from deltaflow.data.truckscenes.convert import TruckScenesGTOptions
from deltaflow.data.truckscenes.preprocess import preprocess_truckscenes
from deltaflow.data.truckscenes.splits import scene_names
from deltaflow.sim.truckscenes_writer import LIDARS, simulate_truckscenes

ts = pytest.importorskip("truckscenes", reason="truckscenes-devkit==1.2.0 (a test dependency) is not installed")
from truckscenes import TruckScenes  # noqa: E402
from truckscenes.utils import splits as official  # noqa: E402
from truckscenes.utils.data_classes import LidarPointCloud  # noqa: E402
from truckscenes.utils.geometry_utils import transform_matrix  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

SWEEPS = 11


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ts_devkit")
    root, logs = simulate_truckscenes(tmp / "root", 2, SWEEPS, seed=3, progress=False)
    summary = preprocess_truckscenes(root, tmp / "h5", "v1.0-mini", progress=False,
                                     options=TruckScenesGTOptions(box_flow="next-box"))
    assert summary.ok
    with pytest.warns(UserWarning, match="weather_annotations"):
        devkit = TruckScenes("v1.0-mini", str(root), verbose=False)
    return root, logs, devkit, tmp / "h5"


def _chain(devkit, scene, channel):
    sample = devkit.get("sample", scene["first_sample_token"])
    sd = devkit.get("sample_data", sample["data"][channel])
    out = [sd]
    while sd["next"]:
        sd = devkit.get("sample_data", sd["next"])
        out.append(sd)
    return out


def _pose(record):
    return transform_matrix(record["translation"], Quaternion(record["rotation"]))


def _h5(h5_dir, name):
    return next(h5_dir.glob(f"*/{name}.h5"))


def test_splits_equal_the_devkit():
    assert scene_names("v1.0-mini", "train") == official.mini_train
    assert scene_names("v1.0-mini", "val") == official.mini_val
    assert scene_names("v1.0-trainval", "train") == official.train
    assert scene_names("v1.0-trainval", "val") == official.val


def test_points_and_poses_equal_the_devkit(street):
    root, logs, devkit, h5_dir = street
    for scene in devkit.scene:
        chains = {c: _chain(devkit, scene, c) for c in LIDARS}
        assert [len(c) for c in chains.values()] == [SWEEPS, SWEEPS]
        with open_log(_h5(h5_dir, scene["name"])) as log:
            keys = log.timestamps
            assert [int(k) for k in keys] == [sd["timestamp"] for sd in chains["LIDAR_LEFT"]]
            for i, key in enumerate(keys):
                ref = chains["LIDAR_LEFT"][i]
                E0 = _pose(devkit.get("ego_pose", ref["ego_pose_token"]))
                parts, ids = [], []
                for u, channel in enumerate(LIDARS):
                    sd = chains[channel][i]
                    pc = LidarPointCloud.from_file(str(root / sd["filename"]))
                    cs = devkit.get("calibrated_sensor", sd["calibrated_sensor_token"])
                    E = _pose(devkit.get("ego_pose", sd["ego_pose_token"]))
                    T = np.linalg.inv(E0) @ E @ _pose(cs)
                    parts.append(pc.points[:3].T @ T[:3, :3].T + T[:3, 3])
                    ids.append(np.full(pc.points.shape[1], u))
                want, want_id = np.concatenate(parts), np.concatenate(ids)
                keep = ~((np.abs(want[:, 0]) < 7.0) & (np.abs(want[:, 1]) < 2.0))
                frame = log.read_frame(key)
                assert len(frame["lidar"]) == int(keep.sum()) > 1000
                np.testing.assert_allclose(frame["lidar"][:, :3], want[keep], atol=2e-5)
                np.testing.assert_array_equal(frame["lidar_id"], want_id[keep])
                np.testing.assert_allclose(frame["pose"], E0, atol=1e-9)
                ground = frame["ground_mask"]
                assert ground[frame["lidar"][:, 2] < 0.2].all()


def test_keyframe_boxes_categories_and_box_flow_equal_the_devkit(street):
    """--box-flow next-box: a moving box's points: our flow is the devkit's box motion to the next sweep (get_boxes
    interpolates it: linear centre and slerp; ours is the screw motion, equal on straight paths)."""
    root, logs, devkit, h5_dir = street
    checked, worst = 0, []
    for scene in devkit.scene:
        left = _chain(devkit, scene, "LIDAR_LEFT")
        with open_log(_h5(h5_dir, scene["name"])) as log:
            for i, sd in enumerate(left[:-1]):
                if not sd["is_key_frame"]:
                    assert "flow" not in log.read_frame(log.timestamps[i])
                    continue
                frame = log.read_frame(log.timestamps[i])
                E0 = _pose(devkit.get("ego_pose", sd["ego_pose_token"]))
                E1 = _pose(devkit.get("ego_pose", left[i + 1]["ego_pose_token"]))
                nxt = {devkit.get("sample_annotation", b.token)["instance_token"]: b
                       for b in devkit.get_boxes(left[i + 1]["token"])}
                p_world = frame["lidar"][:, :3].astype(np.float64) @ E0[:3, :3].T + E0[:3, 3]
                for box in devkit.get_boxes(sd["token"]):
                    ann = devkit.get("sample_annotation", box.token)
                    B0 = transform_matrix(box.center, box.orientation)
                    local = (p_world - B0[:3, 3]) @ B0[:3, :3]
                    inside = np.all(np.abs(local) <= 0.5 * box.wlh[[1, 0, 2]] * [1.1, 1.1, 1.0], axis=1)
                    if inside.sum() < 10:
                        continue
                    attrs = [devkit.get("attribute", a)["name"] for a in ann["attribute_tokens"]]
                    cat = CATEGORY_TO_INDEX[av2_category(box.name, attrs)]
                    assert (frame["flow_category_indices"][inside] == cat).mean() > 0.95
                    b1 = nxt.get(ann["instance_token"])
                    if not ann["next"] or b1 is None or ann["num_lidar_pts"] <= 5:
                        continue
                    turn = (Quaternion(ann["rotation"]).inverse * Quaternion(
                        devkit.get("sample_annotation", ann["next"])["rotation"])).angle
                    if abs(turn) > 0.05:    # a turn: the devkit's chord and our screw motion part by centimetres
                        continue
                    M = np.linalg.inv(E1) @ transform_matrix(b1.center, b1.orientation) @ np.linalg.inv(B0)
                    want = p_world[inside] @ M[:3, :3].T + M[:3, 3] - frame["lidar"][inside, :3]
                    speed = np.linalg.norm(np.asarray(b1.center) - box.center) / 0.1
                    got = frame["flow"][inside]
                    own = frame["flow_category_indices"][inside] == cat
                    np.testing.assert_allclose(got[own], want[own], atol=0.02)
                    checked += speed > 1.0
                    worst.append(float(np.abs(got[own] - want[own]).max()))
    print(f"moving boxes checked: {checked}, max |flow - devkit| {max(worst):.2e} m")
    assert checked >= 2
