"""FlowStream: online inference over a sliding window equals model.predict on that window."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.models.networks.deltaflow import DeltaFlow, DeltaFlowConfig


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    cfg = DeltaFlowConfig(num_frames=3, planes=(16,) * 10, num_layer=(1,) * 9, voxel_size=(0.4, 0.4, 0.4),
                          point_cloud_range=(-12.8, -12.8, -3.2, 12.8, 12.8, 3.2))
    return DeltaFlow(cfg).eval()


def scans(n=6, points=300, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:2, 3] = [0.5 * i, 0.1 * i]
        out.append((rng.uniform(-10, 10, (points + 10 * i, 3)).astype(np.float32), pose, 1000 + 100 * i))
    return out


def test_results_equal_predict_on_the_same_window(small):
    stream = deltaflow.FlowStream(small)
    data = scans()
    for i, (p, pose, t) in enumerate(data):
        flow = stream.push(p, pose, t)
        if i < 2:
            assert flow is None and stream.flow_timestamp is None
            continue
        window = data[i - 2:i + 1]
        expected = small.predict([w[0] for w in window], [w[1] for w in window])
        assert np.array_equal(flow, expected) and flow.shape == (len(data[i - 1][0]), 3)
        assert stream.flow_timestamp == data[i - 1][2]
        assert len(stream.window) == 3    # memory bounded by the window


def test_ground_masks_are_passed_through(small):
    stream = deltaflow.FlowStream(small)
    data = scans(3)
    grounds = [np.arange(len(p)) % 5 == 0 for p, _, _ in data]
    for (p, pose, t), g in zip(data, grounds):
        flow = stream.push(p, pose, t, ground_mask=g)
    expected = small.predict([d[0] for d in data], [d[1] for d in data], grounds)
    assert np.array_equal(flow, expected)


@pytest.mark.parametrize("case, message", [
    ("bad shape", r"scan 1 \(timestamp 1100\): points must have shape \(N, 3\)"),
    ("time backwards", r"scan 1 \(timestamp 900\): timestamps must increase \(previous 1000\)"),
    ("mixed poses", "started with poses; give a pose for every scan or for none"),
    ("non-rigid pose", "scan 1 .*pose.*not a rigid transform"),
    ("ground of wrong length", r"ground mask has shape \(3,\)"),
])
def test_bad_input_names_the_scan(small, case, message):
    stream = deltaflow.FlowStream(small)
    p, pose, t = scans(1)[0]
    stream.push(p, pose, t)
    kwargs = dict(points=p, pose=pose, timestamp=1100)
    if case == "bad shape":
        kwargs["points"] = p[:, :2]
    elif case == "time backwards":
        kwargs["timestamp"] = 900
    elif case == "mixed poses":
        kwargs["pose"] = None
    elif case == "non-rigid pose":
        kwargs["pose"] = np.diag([2.0, 1, 1, 1])
    else:
        kwargs["ground_mask"] = np.zeros(3, bool)
    with pytest.raises(ValueError, match=message):
        stream.push(**kwargs)
    assert len(stream.window) == 1   # a refused scan is not buffered


def test_without_poses_kiss_icp_estimates_them(small):
    pytest.importorskip("kiss_icp", reason="kiss-icp not installed (odometry extra)")
    # A static room of walls seen from an ego moving +0.3 m/frame in x: odometry recovers that motion.
    rng = np.random.default_rng(1)
    walls = np.concatenate([
        np.c_[rng.uniform(-8, 8, 4000), np.full(4000, 6.0), rng.uniform(-1, 2, 4000)],
        np.c_[np.full(4000, 9.0), rng.uniform(-6, 6, 4000), rng.uniform(-1, 2, 4000)],
        np.c_[rng.uniform(-8, 8, 4000), np.full(4000, -5.0), rng.uniform(-1, 2, 4000)],
        np.c_[rng.uniform(-8, 8, 3000), rng.uniform(-5, 6, 3000), np.full(3000, -1.5)],
        np.c_[np.full(3000, -7.0), rng.uniform(-5, 6, 3000), rng.uniform(-1, 2, 3000)],
    ])
    walls = np.concatenate([walls, rng.uniform([-6, -4, -1], [6, 5, 2], (400, 3))])   # clutter
    stream = deltaflow.FlowStream(small, odometry_max_range=30.0)
    for i in range(5):
        local = (walls - [0.3 * i, 0.0, 0.0] + rng.normal(0, 0.005, walls.shape)).astype(np.float32)
        flow = stream.push(local)
    poses = [s.pose for s in stream.window]
    step = np.linalg.inv(poses[-2]) @ poses[-1]
    assert np.abs(step[:3, 3] - [0.3, 0.0, 0.0]).max() < 0.05
    assert flow is not None and np.isfinite(flow).all()
    with pytest.raises(ValueError, match="started without poses"):
        stream.push(walls.astype(np.float32), np.eye(4))


def test_without_poses_and_without_kiss_icp_says_how_to_install(small, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "kiss_icp", None)   # as if not installed
    monkeypatch.setitem(sys.modules, "kiss_icp.config", None)
    stream = deltaflow.FlowStream(small)
    with pytest.raises(ValueError, match="scan 0 has no pose: KISS-ICP is not installed: pip install kiss-icp"):
        stream.push(scans(1)[0][0])


def test_a_pose_far_from_the_previous_one_and_a_missing_model_are_errors(small):
    stream = deltaflow.FlowStream(small)
    (p, pose, t), (p1, _, t1) = scans(2)
    stream.push(p, pose, t)
    far = np.eye(4)
    far[0, 3] = 1e9                                   # a pose in mm, or of another log
    with pytest.raises(ValueError, match=r"scan 1 \(timestamp 1100\): the pose is 1e\+09 m from the previous scan's"):
        stream.push(p1, far, t1)
    with pytest.raises(ValueError, match=r"scan 1 .*points: .* beyond 5,000 m"):
        stream.push(p1 * 1e4, pose, t1)
    with pytest.raises(TypeError, match="FlowStream needs a loaded model .*got NoneType"):
        deltaflow.FlowStream(None)
