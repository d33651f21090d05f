"""GT flow of our nuScenes pipeline (simulated dataroot → our reader → HDF5) against the simulator's
analytic flow, and the screw-motion interpolation of boxes between keyframes."""
import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.nuscenes.flow import interpolate_se3
from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes
from deltaflow.geometry import se3_from_rt
from deltaflow.sim.nuscenes_writer import render_sweeps, simulate_nuscenes, write_dataroot
from deltaflow.sim.scene import rotation_z
from tests.data.nuscenes.helpers import expected_labels, rigid_agents, rigid_street

SWEEPS = 26          # keyframes at sweeps 0, 10, 20; sweeps 21-25 follow the last keyframe


@pytest.fixture(scope="module")
def rigid(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nus_rigid")
    scene, lidar = rigid_street((SWEEPS - 1) * 0.05)
    log = render_sweeps(scene, lidar, SWEEPS, np.random.default_rng(7), "scene-0061")   # a mini train scene
    root = write_dataroot(tmp / "root", "v1.0-mini", [log])
    summary = preprocess_nuscenes(root, tmp / "h5", "v1.0-mini", progress=False)
    assert summary.ok and summary.logs_written == ["scene-0061"], str(summary)
    return log, tmp / "h5" / "train" / "scene-0061.h5"


def compare(log, h5_path):
    """Per labelled frame: (max |flow − truth| on valid points, category mismatches, mask mismatches,
    dynamic points) and the instance pairing of truth and ours."""
    rows, pairs = [], set()
    with open_log(h5_path) as r:
        stamps = r.timestamps
        frames = list(range(0, len(log.sweeps), 2))          # 20 → 10 Hz: every second sweep
        assert len(stamps) == len(frames)
        for k, ts in enumerate(stamps):
            if not r.has(ts, schema.FLOW):
                assert frames[k] % 10 != 0 or k == len(stamps) - 1   # only keyframes (with a successor) carry labels
                continue
            f = r.read_frame(ts)
            np.testing.assert_array_equal(f[schema.LIDAR], log.sweeps[frames[k]].points_ego)
            want = expected_labels(log, frames, k)
            valid = f[schema.FLOW_IS_VALID]
            err = np.abs(f[schema.FLOW].astype(np.float64) - want["flow"]).max(axis=1)
            ego = f[schema.LIDAR] @ f[schema.EGO_MOTION][:3, :3].T + f[schema.EGO_MOTION][:3, 3] - f[schema.LIDAR]
            dynamic = int((np.linalg.norm(want["flow"] - ego, axis=1) > 0.05).sum())
            rows.append((float(err[valid].max()), int((f[schema.FLOW_CATEGORY] != want["category"]).sum()),
                         int((valid != want["valid"]).sum()), dynamic, int((~valid).sum())))
            pairs |= set(zip(want["instance"].tolist(), f[schema.FLOW_INSTANCE].tolist()))
            np.testing.assert_array_equal(f[schema.EVAL_MASK], ~f[schema.GROUND_MASK])
    return rows, pairs


def test_rigid_street_labels_equal_the_analytic_flow(rigid):
    log, h5 = rigid
    rows, pairs = compare(log, h5)
    assert len(rows) == 3                                   # keyframes 0, 10, 20 (20 → sweep 22)
    for max_err, cat_mismatch, mask_mismatch, _, _ in rows:
        assert max_err <= 1e-4 and cat_mismatch == 0 and mask_mismatch == 0, rows
    assert sum(r[3] for r in rows[:2]) > 300                # moving agents (turning ones too) were compared
    # Keyframe 20 is the last one: no track goes on, so every annotated agent's points are not valid.
    assert rows[2][4] > 300 and rows[0][4] < rows[2][4]
    # One instance id per annotated agent, distinct, and 0 off the boxes.
    ours = {}
    for truth_id, our_id in pairs:
        ours.setdefault(truth_id, set()).add(our_id)
    assert ours[0] == {0}
    ids = [next(iter(v)) for k, v in ours.items() if k and v != {0}]
    assert all(len(v) == 1 for v in ours.values()) and len(set(ids)) == len(ids) >= 6


def test_the_far_pedestrian_with_few_points_is_not_valid(rigid):
    log, h5 = rigid
    far = [a.track_uuid for a in log.scene.agents].index("ped-far") + 1
    assert 0 < log.num_interior_points(0)[far - 1] <= 5
    truth = log.subset(range(0, SWEEPS, 2)).analytic_flow(0)
    with open_log(h5) as r:
        f = r.read_frame(r.timestamps[0])
    assert not f[schema.FLOW_IS_VALID][truth["instance"] == far].any()
    assert (f[schema.FLOW_CATEGORY][truth["instance"] == far] == CATEGORY_TO_INDEX["PEDESTRIAN"]).all()


def test_generated_street_exact_where_the_motion_between_annotations_is_rigid(tmp_path):
    """A street of the generator (braking, lane changes, crossing pedestrians): between two keyframes
    0.5 s apart, 2 Hz boxes cannot tell an accelerating object's path, so the labels are exact on the
    objects whose speed and turn rate stay constant until their next annotation, and off elsewhere
    by the path's deviation from the screw motion (centimetres)."""
    root, logs = simulate_nuscenes(tmp_path / "root", 1, 21, seed=4, progress=False)
    summary = preprocess_nuscenes(root, tmp_path / "h5", "v1.0-mini", progress=False)
    assert summary.ok
    log = logs[0]
    exact_points = 0
    with open_log(tmp_path / "h5" / "train" / f"{log.log_id}.h5") as r:
        frames = list(range(0, 21, 2))
        for k, ts in enumerate(r.timestamps):
            if not r.has(ts, schema.FLOW):
                continue
            f = r.read_frame(ts)
            want = expected_labels(log, frames, k)
            valid = f[schema.FLOW_IS_VALID]
            assert (f[schema.FLOW_CATEGORY] == want["category"]).all() and (valid == want["valid"]).all()
            err = np.abs(f[schema.FLOW].astype(np.float64) - want["flow"]).max(axis=1)
            rigid = np.isin(want["instance"], [0, *rigid_agents(log, frames[k])])
            assert err[valid & rigid].max() <= 1e-4
            exact_points += int((valid & rigid & (want["instance"] > 0)).sum())
    assert exact_points > 100


def test_screw_interpolation_follows_a_circular_arc():
    radius, theta = 20.0, 0.4            # a quarter of a 0.8 rad turn: hand-computed on the circle
    B = se3_from_rt(rotation_z(theta), [radius * np.sin(theta), radius * (1 - np.cos(theta)), 0.0])
    half = interpolate_se3(np.eye(4), B, 0.5)
    np.testing.assert_allclose(half[:3, 3], [radius * np.sin(0.2), radius * (1 - np.cos(0.2)), 0.0], atol=1e-12)
    np.testing.assert_allclose(half[:3, :3], rotation_z(0.2), atol=1e-12)
    A = se3_from_rt(rotation_z(1.0), [5.0, -3.0, 0.5])          # the same arc, started elsewhere
    np.testing.assert_allclose(interpolate_se3(A, A @ B, 0.5), A @ half, atol=1e-12)
    straight = interpolate_se3(np.eye(4), se3_from_rt(np.eye(3), [2.0, 0.0, 1.0]), 0.25)
    np.testing.assert_allclose(straight[:3, 3], [0.5, 0.0, 0.25], atol=1e-15)
