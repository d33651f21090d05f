"""The poses check (deltaflow/data/pose_check.py) on real scans: right poses pass, the usual mistakes fail
with their cause named."""
from __future__ import annotations

import numpy as np
import pytest

from deltaflow.data.pose_check import PoseCheckError, check_poses, pair_positions, verify_poses
from deltaflow.geometry import inverse_se3
from deltaflow.sim.kitti_writer import KITTI_00_TR


@pytest.fixture(scope="module")
def ouster(real_recordings):
    """3 real OS1-128 scans, the sensor moving ≈ 2.5 m/s, with their published (GICP-checked) poses."""
    scans = [np.load(real_recordings / "ouster_os1_128" / "derived" / f"scan_{i:02d}.npz") for i in range(3)]
    return [s["points"] for s in scans], np.stack([s["pose_kitti"] for s in scans])


def _check(pts, poses):
    return check_poses(lambda i: pts[i], poses, [0, 1], where="ouster")


def test_right_poses_fit_better_than_no_motion(ouster):
    pts, poses = ouster
    res = _check(pts, poses)
    assert res.ok, res.figures()
    wp, nm = np.median([p.with_poses for p in res.pairs]), np.median([p.no_motion for p in res.pairs])
    assert wp < 0.7 * nm            # 0.084 m vs 0.184 m measured
    assert "poses check: ok" in res.summary()


@pytest.mark.parametrize("mistake, cause", [
    ("camera", "camera-frame poses"),
    ("inverted", "inverted poses"),
    ("still", "stand still"),
    ("backwards", "run backwards"),
])
def test_usual_mistakes_fail_with_their_cause(ouster, mistake, cause):
    pts, poses = ouster
    wrong = {"camera": KITTI_00_TR @ poses @ inverse_se3(KITTI_00_TR),   # KITTI-style cam0 poses
             "inverted": inverse_se3(poses),
             "still": np.tile(np.eye(4), (3, 1, 1)),
             "backwards": poses[::-1].copy()}[mistake]
    res = _check(pts, wrong)
    assert not res.ok and cause in res.cause, (res.figures(), res.cause)
    with pytest.raises(PoseCheckError) as err:
        verify_poses(lambda i: pts[i], wrong, [0, 1], where="ouster")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("ouster: the poses do not fit the scans: ") and "--trust-poses" in msg
    assert verify_poses(lambda i: pts[i], wrong, [0, 1], trust=True).summary().startswith("poses check: FAILED")


def test_poses_of_another_log_fail(ouster, av2_sample):
    """The OS1 scans with the poses of an AV2 drive (another log: other motion, other times)."""
    from deltaflow.data.av2.log import AV2Log

    log = AV2Log(av2_sample / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")
    av2 = np.stack([log.city_SE3_ego(t) for t in log.lidar_timestamps[:2]])
    steps = np.stack([np.eye(4), inverse_se3(av2[0]) @ av2[1]])
    other = np.stack([*steps, steps[1] @ steps[1] @ steps[1]])   # a turn at another speed
    other[1:, :3, 3] *= 6.0
    res = check_poses(lambda i: ouster[0][i], other, [0, 1])
    assert not res.ok and "another log" in res.cause, (res.figures(), res.cause)


def test_too_few_points_is_not_checked():
    pts = [np.random.default_rng(0).uniform(-1, 1, (50, 3)) + 10.0 for _ in range(2)]
    res = check_poses(lambda i: pts[i], np.tile(np.eye(4), (2, 1, 1)), [0])
    assert res.ok and res.pairs == [] and "not checked" in res.summary()


def test_pair_positions_are_spread_and_stay_in_segments():
    assert pair_positions(2, lambda i: True) == [0]
    assert pair_positions(101, lambda i: True) == [0, 50, 99]
    assert pair_positions(6, lambda i: i != 2) == [0, 3, 4]     # a gap after frame 2
    assert pair_positions(1, lambda i: True) == []


def test_moving_poses_for_standing_scans(ouster):
    pts = [ouster[0][0]] * 3                     # one scan three times: the sensor stood still
    drive = np.tile(np.eye(4), (3, 1, 1))
    drive[:, 0, 3] = [0.0, 1.0, 2.0]
    res = check_poses(lambda i: pts[i], drive, [0, 1])
    assert not res.ok and "move while the scans stand still" in res.cause, (res.figures(), res.cause)


def test_right_poses_pass_when_most_points_ride_along_with_the_sensor(ouster):
    """Traffic beside the sensor at its own speed (here: vehicle sides fixed in the sensor frame, lane after
    lane, more than the scene) fits no motion better than the static world does; the poses are still right."""
    pts, poses = ouster
    rng = np.random.default_rng(0)
    n = 120_000
    sides = np.concatenate([np.c_[rng.uniform(-30, 30, n), np.full(n, float(y)) + rng.normal(0, 0.01, n),
                                  rng.uniform(-1.0, 2.0, n)] for y in (-12, -9, -6, -3, 3, 6, 9, 12)])
    crowded = [np.concatenate([p, sides]) for p in pts]
    res = check_poses(lambda i: crowded[i], poses, [0, 1])
    assert all(p.no_motion < 0.5 * p.with_poses for p in res.pairs)    # no motion fits best
    assert res.ok, res.figures()
