"""SceneFlowDataset, collate and augmentations."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from deltaflow.config import ConfigError, validate
from deltaflow.data import schema
from deltaflow.data.augment import AugmentConfig, augment_sample
from deltaflow.data.dataset import SceneFlowDataset, collate
from deltaflow.data.h5io import LogWriter
from deltaflow.geometry import ego_flow, inverse_se3, relative_pose, se3_from_rt

ATTRS = {schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION, schema.ATTR_FRAME: "ego", schema.ATTR_UNITS: "m",
         schema.ATTR_FRAME_RATE: 10.0}


def _pose(i: int) -> np.ndarray:
    R = Rotation.from_euler("zyx", [0.05 * i, 0.01, -0.02]).as_matrix()
    return se3_from_rt(R, [1.5 * i, 0.2 * i, 0.01 * i])


def write_log(path, n_frames=15, labelled=True, points_per_frame=lambda i: 20 + i):
    rng = np.random.default_rng(len(str(path)))
    with LogWriter(path, ATTRS) as w:
        for i in range(n_frames):
            k = points_per_frame(i)
            arrays = {schema.LIDAR: rng.normal(size=(k, 3)).astype(np.float32) + i,
                      schema.GROUND_MASK: np.arange(k) % 3 == 0, schema.POSE: _pose(i)}
            if labelled and i + 1 < n_frames:
                arrays.update({schema.FLOW: rng.normal(size=(k, 3)).astype(np.float32),
                               schema.FLOW_IS_VALID: np.arange(k) % 5 != 0,
                               schema.FLOW_CATEGORY: (np.arange(k) % 31).astype(np.uint8),
                               schema.FLOW_INSTANCE: (np.arange(k) % 7).astype(np.int16)})
            # Timestamps 100 … 1500: string order would put "1000" before "200".
            w.add_frame(100 * (i + 1), arrays)
    return path


def test_frames_in_numeric_order_with_many_frames(tmp_path):
    write_log(tmp_path / "a.h5")
    ds = SceneFlowDataset(tmp_path, num_frames=13)
    assert len(ds) == 14  # frames with flow (the last frame has none)
    s = ds[12]
    assert [f.timestamp for f in s.frames] == [100 * (i + 1) for i in range(1, 14)]
    assert len(s.labels.flow_total) == len(s.frames[-2].points) == 20 + 12
    assert s.frame_interval_s == pytest.approx(0.1)


def test_history_is_clamped_at_the_start(tmp_path):
    write_log(tmp_path / "a.h5")
    ds = SceneFlowDataset(tmp_path, num_frames=5)
    assert [f.timestamp for f in ds[1].frames] == [100, 100, 100, 200, 300]
    assert ds.frame_positions(0) == [0, 0, 0, 0, 1]
    assert np.array_equal(ds[1].frames[0].points, ds[1].frames[2].points)


def test_index_kinds(tmp_path):
    write_log(tmp_path / "a.h5")
    write_log(tmp_path / "b.h5", n_frames=4, labelled=False)
    assert len(SceneFlowDataset(tmp_path, 2, index="flow")) == 14
    assert len(SceneFlowDataset(tmp_path, 2, index="all")) == 14 + 3
    ev = SceneFlowDataset(tmp_path, 2, index="eval")
    assert [ev.entries[i][1] for i in range(len(ev))] == [0, 5, 10]  # every 5th frame with flow
    unlabelled = [SceneFlowDataset(tmp_path, 2, index="all")[i] for i in range(14, 17)]
    assert all(s.labels is None for s in unlabelled)
    with pytest.raises(ValueError, match="num_frames"):
        SceneFlowDataset(tmp_path, 1)


def test_collate_concatenates_with_offsets(tmp_path):
    write_log(tmp_path / "a.h5")
    ds = SceneFlowDataset(tmp_path, num_frames=3)
    samples = [ds[2], ds[5]]
    b = collate(samples)
    assert b.frames.num_frames == 3 and b.frames.batch_size == 2
    for f in range(3):
        counts = [len(s.frames[f].points) for s in samples]
        assert b.frames.offsets[f].tolist() == [0, counts[0], counts[0] + counts[1]]
        assert torch.equal(b.frames.points[f][counts[0]:], torch.from_numpy(samples[1].frames[f].points))
        assert b.frames.ground_mask[f].dtype == torch.bool
    assert b.frames.poses.dtype == torch.float64 and b.frames.poses.shape == (2, 3, 4, 4)
    assert torch.equal(b.frames.poses[1, 0], torch.from_numpy(_pose(4)))
    assert b.labels.flow_total.shape == (22 + 25, 3) and b.labels.instance.dtype == torch.int64
    assert b.timestamps.tolist() == [[200, 300, 400], [500, 600, 700]]
    assert b.eval_mask is None and b.frame_interval_s == pytest.approx(0.1)
    assert not torch.isnan(b.frames.points[0]).any()


def test_real_sample_through_the_dataset(preprocessed_real, reference_frame):
    ds = SceneFlowDataset(preprocessed_real, num_frames=5)
    assert len(ds) == 1
    s = ds[0]
    assert [f.timestamp for f in s.frames] == [int(reference_frame["timestamp_ns"][0])] * 4 + [
        int(reference_frame["timestamp_ns"][1])]
    assert np.array_equal(s.frames[-2].points, reference_frame["pc0"])  # ground points kept
    assert np.array_equal(s.frames[-2].ground_mask, reference_frame["is_ground0"])
    assert np.array_equal(s.labels.category, reference_frame["category_index"])
    # Ego flow from the two poses in float64 equals the float64 ego motion of the README.
    T = relative_pose(s.frames[-1].pose, s.frames[-2].pose)
    np.testing.assert_allclose(T, reference_frame["ego_motion_f64"], atol=1e-12)


def _sample(tmp_path):
    write_log(tmp_path / "a.h5")
    return SceneFlowDataset(tmp_path, num_frames=3)[4]


def test_flip_and_height_offset_keep_ego_motion_consistent(tmp_path):
    s = _sample(tmp_path)
    cfg = AugmentConfig(height_offset_p=1.0, flip_x_p=1.0, flip_y_p=0.0)
    a = augment_sample(s, cfg, np.random.default_rng(0))
    dz = float(a.frames[0].points[0, 2] - s.frames[0].points[0, 2])
    assert 0.5 <= dz <= 2.0
    sign = np.array([-1.0, 1.0, 1.0])
    for f0, f1 in zip(s.frames, a.frames):
        np.testing.assert_allclose(f1.points, f0.points * sign + [0, 0, dz], atol=1e-5)
    # Ego flow of the augmented frame = the mirrored ego flow of the original (no (R − I)·dz term).
    T = relative_pose(s.frames[-1].pose, s.frames[-2].pose)
    Ta = inverse_se3(a.frames[-1].pose) @ a.frames[-2].pose
    np.testing.assert_allclose(ego_flow(Ta, a.frames[-2].points.astype(np.float64)),
                               ego_flow(T, s.frames[-2].points.astype(np.float64)) * sign, atol=1e-5)
    assert np.linalg.det(Ta[:3, :3]) == pytest.approx(1.0)       # relative pose stays a rotation
    np.testing.assert_allclose(a.labels.flow_total, s.labels.flow_total * sign.astype(np.float32))
    assert a.labels.is_valid is s.labels.is_valid


def test_yaw_rotation_turns_points_flows_and_ego_motion_together(tmp_path):
    s = _sample(tmp_path)
    cfg = AugmentConfig(height_offset_p=0.0, flip_x_p=0.0, flip_y_p=1.0, rotate_z_p=1.0, rotate_z_max_deg=90.0)
    a = augment_sample(s, cfg, np.random.default_rng(3))
    # recover θ from one point: y-flip, then a turn by θ
    p0, p1 = s.frames[0].points[0].astype(np.float64), a.frames[0].points[0].astype(np.float64)
    q = p0 * [1.0, -1.0, 1.0]
    theta = np.arctan2(p1[1], p1[0]) - np.arctan2(q[1], q[0])
    c, sn = np.cos(theta), np.sin(theta)
    L = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, 1.0])
    assert 1e-3 < abs(np.rad2deg(theta) % 360.0) and abs(((np.rad2deg(theta) + 180) % 360) - 180) <= 90.0
    for f0, f1 in zip(s.frames, a.frames):
        np.testing.assert_allclose(f1.points, f0.points.astype(np.float64) @ L.T, atol=1e-4)
    T = relative_pose(s.frames[-1].pose, s.frames[-2].pose)
    Ta = inverse_se3(a.frames[-1].pose) @ a.frames[-2].pose
    np.testing.assert_allclose(ego_flow(Ta, a.frames[-2].points.astype(np.float64)),
                               ego_flow(T, s.frames[-2].points.astype(np.float64)) @ L.T, atol=1e-4)
    assert np.linalg.det(Ta[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(a.labels.flow_total, s.labels.flow_total.astype(np.float64) @ L.T, atol=1e-5)
    # off by default: the default config leaves directions alone
    b = augment_sample(s, AugmentConfig(height_offset_p=0.0, flip_x_p=0.0, flip_y_p=0.0), np.random.default_rng(3))
    np.testing.assert_array_equal(b.frames[0].points, s.frames[0].points)


def test_augmentation_is_seeded(tmp_path):
    write_log(tmp_path / "a.h5")
    cfg = AugmentConfig(jitter_sigma_m=0.01)
    d1 = SceneFlowDataset(tmp_path, 3, augment=cfg, seed=7)
    d2 = SceneFlowDataset(tmp_path, 3, augment=cfg, seed=7)
    assert np.array_equal(d1[3].frames[0].points, d2[3].frames[0].points)
    d2.set_epoch(1)
    assert not np.array_equal(d1[3].frames[0].points, d2[3].frames[0].points)
    # Over many draws the probabilities are the configured ones (0.8 height, 0.2 per flip).
    rng = np.random.default_rng(0)
    s = d1[0]
    flips = [augment_sample(s, AugmentConfig(), rng).frames[0].pose[0, 0] * s.frames[0].pose[0, 0] < 0
             for _ in range(2000)]
    assert 0.17 < np.mean(flips) < 0.23


def test_augment_config_is_strict():
    with pytest.raises(ConfigError, match="unknown key"):
        validate(AugmentConfig, {"flip_z_p": 0.2}, "augment")
    with pytest.raises(ConfigError):
        validate(AugmentConfig, {"height_offset_range_m": [2.0, 0.5]}, "augment")
    assert validate(AugmentConfig, {"height_offset_range_m": [-0.5, 2.0]}, "augment").height_offset_range_m == (-0.5, 2.0)


def test_dataset_pickles_without_open_files(tmp_path):
    import pickle

    write_log(tmp_path / "a.h5")
    ds = SceneFlowDataset(tmp_path, num_frames=2)
    first = ds[0]
    clone = pickle.loads(pickle.dumps(ds))  # what a spawned DataLoader worker receives
    assert np.array_equal(clone[0].frames[0].points, first.frames[0].points)
