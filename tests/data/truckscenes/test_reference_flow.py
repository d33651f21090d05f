"""--box-flow reference (the default): the labels equal what the devkit's box_velocity and points_in_box give
on a simulated dataroot, and the grown box and the overlap rule hold on hand-made boxes."""
import copy

import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.h5io import open_log
from deltaflow.data.nuscenes.tables import Box
from deltaflow.data.truckscenes.categories import REFERENCE_TO_AV2
from deltaflow.data.truckscenes.convert import TruckScenesGTOptions
from deltaflow.data.truckscenes.flow import reference_flow_labels
from deltaflow.data.truckscenes.preprocess import preprocess_truckscenes
from deltaflow.data.truckscenes.tables import TruckScenesTables
from deltaflow.sim.truckscenes_writer import simulate_truckscenes

pytest.importorskip("truckscenes", reason="truckscenes-devkit==1.2.0 (a test dependency) is not installed")
from truckscenes import TruckScenes  # noqa: E402
from truckscenes.utils.geometry_utils import points_in_box, transform_matrix  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

CAR, TRUCK = CATEGORY_TO_INDEX["REGULAR_VEHICLE"], CATEGORY_TO_INDEX["TRUCK"]


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ts_reference")
    root, _ = simulate_truckscenes(tmp / "root", 2, 11, seed=3, progress=False)
    assert preprocess_truckscenes(root, tmp / "h5", "v1.0-mini", progress=False).ok
    with pytest.warns(UserWarning, match="weather_annotations"):
        devkit = TruckScenes("v1.0-mini", str(root), verbose=False)
    return root, devkit, tmp / "h5"


def _pose(record):
    return transform_matrix(record["translation"], Quaternion(record["rotation"]))


def test_box_velocity_equals_the_devkit(street):
    root, devkit, _ = street
    tables = TruckScenesTables(root, "v1.0-mini")
    boxes = [b for s in devkit.sample for b in tables.boxes(s["token"])]
    anns = [a for s in devkit.sample for a in s["anns"]]
    want = np.array([devkit.box_velocity(a) for a in anns])
    got = np.array([b.velocity for b in boxes])
    assert len(boxes) == len(anns) > 0
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], rtol=0, atol=1e-9)
    assert (np.linalg.norm(want, axis=1) > 1.0).sum() >= 4          # moving boxes are among them


def test_keyframe_labels_equal_the_devkit_rule(street):
    """Every keyframe label rebuilt from the devkit: box_velocity in the keyframe's ego frame × Δt of the
    LIDAR_LEFT sweeps, boxes grown (length + |v|Δt/2, height + 0.2 m) and points_in_box(wlh_factor=1.1)."""
    _, devkit, h5_dir = street
    frames = moving = 0
    worst, in_moving = 0.0, 0
    for scene in devkit.scene:
        sd = devkit.get("sample_data", devkit.get("sample", scene["first_sample_token"])["data"]["LIDAR_LEFT"])
        with open_log(next(h5_dir.glob(f"*/{scene['name']}.h5"))) as log:
            for i in range(len(log.timestamps) - 1):
                nxt = devkit.get("sample_data", sd["next"])
                if sd["is_key_frame"]:
                    frame = log.read_frame(log.timestamps[i])
                    E0, E1 = _pose(devkit.get("ego_pose", sd["ego_pose_token"])), _pose(devkit.get("ego_pose", nxt["ego_pose_token"]))
                    dt = (nxt["timestamp"] - sd["timestamp"]) * 1e-6
                    p = frame["lidar"][:, :3].astype(np.float64)
                    M = np.linalg.inv(E1) @ E0
                    flow = p @ M[:3, :3].T + M[:3, 3] - p
                    best, step_of = np.zeros(len(p)), np.zeros((len(p), 3))
                    valid, cat, owned = np.ones(len(p), bool), np.zeros(len(p), np.uint8), np.zeros(len(p), bool)
                    world = p @ E0[:3, :3].T + E0[:3, 3]
                    for box in devkit.get_boxes(sd["token"]):
                        v = devkit.box_velocity(box.token)
                        if np.isnan(v).any():
                            continue
                        v = E0[:3, :3].T @ v
                        grown = copy.deepcopy(box)
                        grown.wlh = grown.wlh + [0.0, np.linalg.norm(v) * dt / 2, 0.2]
                        inside = points_in_box(grown, world.T, wlh_factor=1.1)
                        cat[inside] = CATEGORY_TO_INDEX[REFERENCE_TO_AV2[box.name]]
                        if inside.sum() <= 5:
                            valid[inside] = False
                            continue
                        wins = inside & (np.linalg.norm(v * dt) > best)
                        step_of[wins], best[wins], owned[wins] = v * dt, np.linalg.norm(v * dt), True
                        moving += np.linalg.norm(v) > 1.0
                    np.testing.assert_allclose(frame["flow"], flow + step_of, rtol=0, atol=1e-4)
                    worst = max(worst, float(np.abs(frame["flow"] - (flow + step_of)).max()))
                    in_moving += int((best > 0.1).sum())
                    np.testing.assert_array_equal(frame["flow_is_valid"], valid)
                    np.testing.assert_array_equal(frame["flow_category_indices"], cat)
                    np.testing.assert_array_equal(frame["flow_instance_id"] > 0, owned)
                    frames += 1
                sd = nxt
    print(f"keyframes checked: {frames}, moving boxes: {moving}, their points: {in_moving}, "
          f"max |flow - devkit rule| {worst:.1e} m")
    assert frames >= 4 and moving >= 4


def _box(token, cls, centre, lwh, velocity, yaw=0.0):
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = centre
    return Box(instance_token=token, category=cls, av2_category="", world_SE3_box=T, size_lwh=np.array(lwh, float),
               num_lidar_pts=100, next_world_SE3_box=None, next_timestamp_us=None,
               velocity=np.array(velocity, float))


def _labels(points, boxes, ego1_x=0.0):
    E1 = np.eye(4)
    E1[0, 3] = ego1_x
    ids = {b.instance_token: k + 1 for k, b in enumerate(boxes)}
    return reference_flow_labels(np.array(points, float), np.eye(4), E1, 0, 100_000, boxes, ids,
                                 TruckScenesGTOptions())


def test_grown_box_membership_by_hand():
    """A 4 × 2 × 1.5 m car at x = 10 m moving 10 m/s along x, Δt = 0.1 s: half length (4 + 10·0.1/2)·1.1/2
    = 2.475 m, half width 1.1 m, half height (1.5 + 0.2)·1.1/2 = 0.935 m; the ego moves 0.5 m forward."""
    car = _box("car", "vehicle.car", [10.0, 0.0, 0.75], [4.0, 2.0, 1.5], [10.0, 0.0, 0.0])
    core = [[10.0 + 0.1 * k, 0.0, 0.75] for k in range(6)]
    edge_in = [[12.47, 0, 0.75], [12.3, 0, 0.75], [10, 1.09, 0.75], [10, 0, 0.75 + 0.93], [7.53, 0, 0.75]]
    edge_out = [[12.48, 0, 0.75], [10, 1.11, 0.75], [10, 0, 0.75 + 0.94], [7.52, 0, 0.75]]
    out = _labels(core + edge_in + edge_out, [car], ego1_x=0.5)
    n_in = len(core) + len(edge_in)
    np.testing.assert_allclose(out["flow"][:n_in], [[0.5, 0.0, 0.0]] * n_in, atol=1e-6)   # -0.5 ego + 1.0 box
    np.testing.assert_allclose(out["flow"][n_in:], [[-0.5, 0.0, 0.0]] * len(edge_out), atol=1e-6)
    assert (out["instance"][:n_in] == 1).all() and (out["instance"][n_in:] == 0).all()
    assert (out["category"][:n_in] == CAR).all() and out["is_valid"].all()


def test_overlap_keeps_the_larger_flow_by_hand():
    """Car (0.5 m per frame) and truck (0.8 m) overlap on x ∈ [1.4, 2.34]: the truck's flow and instance win in
    either order, the class is the later box's; a standing box gives no instance; ≤ 5 points: not valid
    (the flow of the box already there kept); a box without a velocity is skipped."""
    car = _box("car", "vehicle.car", [0.0, 0.0, 0.5], [4.0, 2.0, 1.0], [5.0, 0.0, 0.0])
    truck = _box("truck", "vehicle.truck", [2.5, 0.0, 0.5], [4.0, 2.0, 1.0], [0.0, -8.0, 0.0], yaw=np.pi / 2)
    still = _box("still", "vehicle.car", [-20.0, 0.0, 0.5], [4.0, 2.0, 1.0], [0.0, 0.0, 0.0])
    sparse = _box("sparse", "vehicle.car", [-1.5, 0.0, 1.3], [1.0, 1.0, 1.0], [1.0, 0.0, 0.0])
    lone = _box("lone", "vehicle.car", [20.0, 0.0, 0.5], [4.0, 2.0, 1.0], [np.nan] * 3)
    both = [[1.5 + 0.1 * k, 0.0, 0.5] for k in range(6)]
    car_only = [[-1.0 + 0.1 * k, 0.0, 0.5] for k in range(6)]
    in_sparse = [[-1.5, 0.0, 1.0]]                     # in the car (top 0.5 + 1.2·1.1/2 = 1.16) and the sparse box
    still_pts = [[-20.0 + 0.1 * k, 0.0, 0.5] for k in range(6)]
    lone_pts = [[20.0, 0.0, 0.5]]
    points = both + car_only + in_sparse + still_pts + lone_pts
    for order, overlap_cls in (([car, truck], TRUCK), ([truck, car], CAR)):
        out = _labels(points, order + [still, sparse, lone])
        np.testing.assert_allclose(out["flow"][:6], [[0.0, -0.8, 0.0]] * 6, atol=1e-6)
        car_id, truck_id = (1, 2) if order[0] is car else (2, 1)
        assert (out["instance"][:6] == truck_id).all() and (out["category"][:6] == overlap_cls).all()
        np.testing.assert_allclose(out["flow"][6:13], [[0.5, 0.0, 0.0]] * 7, atol=1e-6)
        np.testing.assert_allclose(out["flow"][13:], 0.0, atol=1e-6)
        assert (out["instance"][6:13] == car_id).all() and (out["instance"][13:] == 0).all()
        assert (out["category"][6:19] == CAR).all() and out["category"][19] == 0
        assert list(np.flatnonzero(~out["is_valid"])) == [12]
