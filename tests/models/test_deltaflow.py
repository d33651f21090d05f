"""ΔFlow: parameter counts, parity with the reference on its own weights, checkpoints, validation."""
import warnings

import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.config import ConfigError
from deltaflow.models.checkpoint import CheckpointError, save_checkpoint
from deltaflow.models.config import DeltaFlowConfig
from deltaflow.models.deltaflow import DeltaFlow
from deltaflow.ops.voxelize import linear_keys


def n_params(model):
    return sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize("num_layer, expected", [
    ((2,) * 9, 19_938_339),              # reference default (fixtures TSV / SPEC §2)
    ((1,) * 9, 10_575_715),              # SPEC: ≈10.58 M
    ((2, 3, 4, 6, 2, 2, 2, 2, 2), 42_063_395),  # MinkUNet-34, SPEC: ≈42.06 M
])
def test_parameter_counts(num_layer, expected):
    assert n_params(DeltaFlow(DeltaFlowConfig(num_layer=num_layer))) == expected


def test_state_dict_layout_equals_reference(fixtures_dir):
    rows = [l.split("\t") for l in (fixtures_dir / "deltaflow_default_state_dict_keys.tsv").read_text().splitlines()]
    ref = {name: tuple(int(v) for v in shape.strip("()").split(",") if v.strip()) for name, shape, _ in rows}
    ours = {k: tuple(v.shape) for k, v in DeltaFlow().state_dict().items()}
    assert ours == ref


@pytest.fixture(scope="module")
def reference(fixtures_dir):
    d = fixtures_dir / "deltaflow_small_5f"
    inp, exp = np.load(d / "input.npz"), np.load(d / "expected.npz")
    frames = [inp[f"frame{i}"] for i in range(int(inp["num_frames"]))]
    poses = [inp[f"pose{i}"] for i in range(int(inp["num_frames"]))]
    model = deltaflow.load(d / "reference.ckpt", device="cpu")
    return model, frames, poses, dict(exp)


def test_parity_with_reference_outputs(reference):
    model, frames, poses, exp = reference
    flow = model.predict(frames, poses)
    assert flow.dtype == np.float32 and flow.shape == exp["total_flow"].shape
    assert np.abs(flow - exp["total_flow"]).max() <= 1e-4
    assert model.last_num_delta_voxels == int(exp["num_delta_voxels"]) == 28842


def test_parity_of_intermediates(reference):
    from deltaflow.data.batch import offsets_from_counts
    from deltaflow.models.base import frames_from_numpy

    model, frames, poses, exp = reference
    with torch.no_grad():
        out = model(frames_from_numpy(frames, poses, None, 5))
    grid = model.config.grid_size
    # Δ sparse tensor entering the backbone: same sites, same features (rows matched by key).
    ref_keys = linear_keys(torch.from_numpy(exp["delta_indices_bxyz"]).long(), grid)
    assert torch.equal(torch.sort(ref_keys).values, out.extras["delta_keys"])
    order = torch.argsort(ref_keys)
    # float64 ego compensation vs the reference's float32: differences are float32 rounding (~1e-6 rel).
    assert np.allclose(out.extras["delta_features"].numpy(), exp["delta_features"][order.numpy()], rtol=1e-5, atol=1e-5)
    # In-range points of P_{t−1}, their 16-d features, and the residual on them.
    assert np.array_equal(np.nonzero(out.in_range.numpy())[0], exp["valid_point_index"])
    # Our point features are listed voxel by voxel; "point_rows" says which point each row is.
    rows = out.extras["point_rows"].numpy()
    assert np.array_equal(np.sort(rows), exp["valid_point_index"])
    ref_row = np.searchsorted(exp["valid_point_index"], rows)
    assert np.allclose(out.extras["point_features"].numpy(), exp["pc0_point_features"][ref_row], rtol=1e-5, atol=1e-5)
    ref_out_keys = linear_keys(torch.from_numpy(exp["backbone_out_indices_bxyz"]).long(), grid)
    ours = dict(zip(out.extras["backbone_keys"].tolist(), out.extras["backbone_features"].numpy()))
    ref_feats = exp["backbone_out_features"]
    diff = max(np.abs(ours[k] - ref_feats[i]).max() for i, k in enumerate(ref_out_keys.tolist()))
    assert diff < 1e-4
    # Ego flow is float64 here (T = inv(pose_t)·pose_{t−1}); the reference applies a float32 T, which
    # is off by up to ~3e-5 m on points 100+ m away.
    from deltaflow.geometry import ego_flow, relative_pose

    f64 = ego_flow(relative_pose(poses[-1], poses[-2]), frames[-2].astype(np.float64))
    assert np.abs(out.flow_ego.numpy() - f64).max() < 1e-6
    assert np.abs(out.flow_ego.numpy() - exp["ego_flow"]).max() < 5e-5
    assert out.offsets.tolist() == offsets_from_counts([len(frames[-2])]).tolist()


def test_out_of_range_points_get_ego_flow_only(reference):
    model, frames, poses, exp = reference
    flow = model.predict(frames, poses)
    outside = np.setdiff1d(np.arange(len(flow)), exp["valid_point_index"])
    assert len(outside) > 1000
    assert np.abs(flow[outside] - exp["ego_flow"][outside]).max() < 5e-5
    assert np.array_equal(flow[outside], model.predict(frames, poses)[outside])


def test_own_checkpoint_round_trip(reference, tmp_path):
    model, frames, poses, _ = reference
    path = save_checkpoint(model, tmp_path / "m.pt")
    again = deltaflow.load(path, device="cpu")
    assert again.config == model.config
    assert np.array_equal(again.predict(frames, poses), model.predict(frames, poses))


def test_num_frames_override_runs_on_more_history(reference):
    model, frames, poses, _ = reference
    d = "deltaflow_small_5f/reference.ckpt"
    ten = deltaflow.load(model_path(d), device="cpu", num_frames=7)
    assert ten.config.num_frames == 7
    flow = ten.predict(frames[:1] * 2 + frames, poses[:1] * 2 + poses)
    assert flow.shape == (len(frames[-2]), 3) and np.isfinite(flow).all()


def model_path(rel):
    from tests.conftest import FIXTURES

    return FIXTURES / rel


def test_strict_loading_reports_bad_keys(reference, tmp_path):
    model, *_ = reference
    raw = torch.load(model_path("deltaflow_small_5f/reference.ckpt"), map_location="cpu", weights_only=False)
    sd = raw["state_dict"]
    del sd["model.flowdecoder.PPmodel_flow.3.bias"]
    sd["model.extra.weight"] = torch.zeros(1)
    sd["model.backbone.conv_input.0.weight"] = torch.zeros(8, 3, 3, 3, 16)
    torch.save(raw, tmp_path / "bad.ckpt")
    with pytest.raises(CheckpointError) as err:
        deltaflow.load(tmp_path / "bad.ckpt", device="cpu")
    msg = str(err.value)
    assert "missing (1): flowdecoder.PPmodel_flow.3.bias" in msg
    assert "unexpected (1): extra.weight" in msg
    assert "mis-shaped (1): backbone.conv_input.0.weight checkpoint (8, 3, 3, 3, 16) vs model (16, 3, 3, 3, 16)" in msg


def test_presets_build_with_paper_constants():
    lb = deltaflow.load("deltaflow-av2-leaderboard", device="cpu")
    assert lb.config.grid_size == (512, 512, 40) and lb.config.voxel_size == (0.15, 0.15, 0.15)
    assert n_params(lb) == 19_938_339
    local = deltaflow.load("deltaflow-local", device="cpu", num_frames=10)
    assert local.config.grid_size == (512, 512, 32) and local.config.num_frames == 10
    assert not lb.training


@pytest.mark.parametrize("overrides, message", [
    ({"num_frames": 1}, "num_frames must be ≥ 2"),
    ({"voxel_size": (0.2, 0.2, 6.4)}, "gives 1 cell on z"),
    ({"point_cloud_range": (-50.0, -50.0, -3.2, 50.0, 50.0, 3.2)}, "not divisible by 16"),
    ({"voxel_size": (0.3, 0.2, 0.2)}, "not a whole number of voxels"),
    ({"num_frame": 3}, "unknown key"),
])
def test_config_validation_names_the_fix(overrides, message):
    with pytest.raises(ConfigError, match=message):
        deltaflow.load("deltaflow-local", device="cpu", **overrides)


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    cfg = DeltaFlowConfig(num_frames=3, planes=(16, 16, 16, 16, 16, 16, 16, 16, 16, 16), num_layer=(1,) * 9,
                          voxel_size=(0.4, 0.4, 0.4), point_cloud_range=(-12.8, -12.8, -3.2, 12.8, 12.8, 3.2))
    return DeltaFlow(cfg).eval()


class TestBadInput:
    """Static world, ego moving +0.5 m in x per frame: static points of P_{t−1} flow by (−0.5, 0, 0)."""

    @staticmethod
    def sample(n=500, seed=0):
        rng = np.random.default_rng(seed)
        frames = [rng.uniform(-10, 10, (n, 3)).astype(np.float32) for _ in range(3)]
        poses = [np.eye(4) for _ in range(3)]
        for i, p in enumerate(poses):
            p[0, 3] = 0.5 * i
        return frames, poses

    def test_frames_poses_mismatch(self, small):
        frames, poses = self.sample()
        with pytest.raises(ValueError, match="3 frames but 2 poses"):
            small.predict(frames, poses[:2])

    def test_too_few_frames(self, small):
        frames, poses = self.sample()
        with pytest.raises(ValueError, match="num_frames=3 .* got 2.*duplicate the oldest"):
            small.predict(frames[1:], poses[1:])

    def test_non_rigid_pose(self, small):
        frames, poses = self.sample()
        poses[0] = poses[0].copy()
        poses[0][0, 0] = 2.0
        with pytest.raises(ValueError, match="pose of frame 0 of 3.*not a rigid transform"):
            small.predict(frames, poses)

    def test_empty_target_frame_gives_empty_flow(self, small):
        frames, poses = self.sample()
        frames[1] = np.zeros((0, 3), np.float32)
        assert small.predict(frames, poses).shape == (0, 3)

    def test_all_points_out_of_range_give_ego_flow(self, small):
        frames, poses = self.sample()
        frames = [f + 100 for f in frames]
        flow = small.predict(frames, poses)
        assert small.last_num_delta_voxels == 0
        assert np.allclose(flow, [[-0.5, 0.0, 0.0]], atol=1e-6)

    def test_nan_points_dropped_and_reported(self, small):
        frames, poses = self.sample()
        frames[1] = frames[1].copy()
        frames[1][:5] = np.nan
        frames[0] = frames[0].copy()
        frames[0][7] = np.inf
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            flow = small.predict(frames, poses)
        text = " ".join(str(x.message) for x in w)
        assert "frame 1 of 3 (P_t-1): 5 points with NaN/Inf" in text and "frame 0 of 3: 1 points" in text
        assert np.isnan(flow[:5]).all() and np.isfinite(flow[5:]).all()

    def test_ground_points_get_ego_flow(self, small):
        frames, poses = self.sample()
        ground = [np.zeros(len(f), bool) for f in frames]
        ground[1][:100] = True
        flow = small.predict(frames, poses, ground)
        assert np.allclose(flow[:100], [[-0.5, 0.0, 0.0]], atol=1e-6)
        assert not np.allclose(flow[100:], [[-0.5, 0.0, 0.0]], atol=1e-6)

    def test_batch_of_two_equals_two_single_samples(self, small):
        from deltaflow.data.batch import Frames, offsets_from_counts
        from deltaflow.models.base import frames_from_numpy

        a, pa = self.sample(300, 1)
        b, pb = self.sample(400, 2)
        fa, fb = frames_from_numpy(a, pa, None, 3), frames_from_numpy(b, pb, None, 3)
        both = Frames(points=[torch.cat([x, y]) for x, y in zip(fa.points, fb.points)],
                      offsets=[offsets_from_counts([len(x), len(y)]) for x, y in zip(fa.points, fb.points)],
                      poses=torch.cat([fa.poses, fb.poses]),
                      ground_mask=[torch.cat([x, y]) for x, y in zip(fa.ground_mask, fb.ground_mask)])
        with torch.no_grad():
            ab = small(both).flow_total
            sa, sb = small(fa).flow_total, small(fb).flow_total
        assert torch.allclose(ab, torch.cat([sa, sb]), atol=1e-5)


def test_history_moves_into_the_ego_frame_of_p_t_which_stays_as_given():
    from deltaflow.models.base import frames_from_numpy
    from deltaflow.models.deltaflow import frames_in_latest_ego

    rng = np.random.default_rng(0)
    pts = [rng.uniform(-50, 50, (100, 3)).astype(np.float32) for _ in range(3)]
    yaw = [0.0, 0.1, 0.25]
    poses = []
    for i, a in enumerate(yaw):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:3, 3] = [1000.0 + 3 * i, -500.0 + i, 0.2 * i]  # world coordinates far from the origin
        poses.append(T)
    moved, rel = frames_in_latest_ego(frames_from_numpy(pts, poses, None, 3))
    assert torch.equal(moved[-1], torch.from_numpy(pts[-1]))  # bit for bit: no inv(pose_t)·pose_t rounding
    assert torch.equal(rel[0, -1], torch.eye(4, dtype=torch.float64))
    for f in range(2):  # T = inv(pose_t)·pose_f applied in float64, then rounded to float32
        T = np.linalg.inv(poses[-1]) @ poses[f]
        expected = (pts[f].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        assert np.array_equal(moved[f].numpy(), expected)
