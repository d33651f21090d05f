"""ΔFlow: parameter counts, checkpoints, validation, bad input (parity with the reference: test_reference_parity.py)."""
import warnings

import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.config import ConfigError
from deltaflow.models.checkpoint import CheckpointError, save_checkpoint
from deltaflow.models.networks.deltaflow import DeltaFlow, DeltaFlowConfig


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
    from deltaflow.models.blocks.residual_flow import EgoCompensation

    rng = np.random.default_rng(0)
    pts = [rng.uniform(-50, 50, (100, 3)).astype(np.float32) for _ in range(3)]
    yaw = [0.0, 0.1, 0.25]
    poses = []
    for i, a in enumerate(yaw):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:3, 3] = [1000.0 + 3 * i, -500.0 + i, 0.2 * i]  # world coordinates far from the origin
        poses.append(T)
    ego = EgoCompensation(frames_from_numpy(pts, poses, None, 3), "float64")
    moved, rel = ego.points, ego.rel
    assert torch.equal(moved[-1], torch.from_numpy(pts[-1]))  # bit for bit: no inv(pose_t)·pose_t rounding
    assert torch.equal(rel[0, -1], torch.eye(4, dtype=torch.float64))
    for f in range(2):  # T = inv(pose_t)·pose_f applied in float64, then rounded to float32
        T = np.linalg.inv(poses[-1]) @ poses[f]
        expected = (pts[f].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        assert np.array_equal(moved[f].numpy(), expected)


def test_reference_gru_decoder_and_other_decoder_options(tmp_path, fixtures_dir):
    """decoder_option 'deflow' is the reference's SparseGRUHead (our GRU decoder, its names); every other
    option builds the MLP head, as the reference does, and the load report says so."""
    from tests.models.reference_ckpt import reference_style_checkpoint

    lb = deltaflow.load(fixtures_dir / "deltaflow_lb_small_5f" / "reference.ckpt", device="cpu")
    gru = DeltaFlow(lb.config.model_copy(update={"decoder": "gru"}))
    head = {k: tuple(v.shape) for k, v in gru.state_dict().items() if k.startswith("flowdecoder.")}
    assert {k: s for k, s in head.items() if "num_batches" not in k} == {
        "flowdecoder.gru.convz.weight": (16, 32, 1), "flowdecoder.gru.convz.bias": (16,),
        "flowdecoder.gru.convr.weight": (16, 32, 1), "flowdecoder.gru.convr.bias": (16,),
        "flowdecoder.gru.convq.weight": (16, 32, 1), "flowdecoder.gru.convq.bias": (16,),
        "flowdecoder.decoder.0.weight": (32, 32), "flowdecoder.decoder.0.bias": (32,),
        "flowdecoder.decoder.1.weight": (32,), "flowdecoder.decoder.1.bias": (32,),
        "flowdecoder.decoder.1.running_mean": (32,), "flowdecoder.decoder.1.running_var": (32,),
        "flowdecoder.decoder.3.weight": (3, 32), "flowdecoder.decoder.3.bias": (3,)}
    path = reference_style_checkpoint("deltaflow_lb_small_5f", gru, tmp_path / "gru.ckpt", {"decoder_option": "deflow"})
    loaded = deltaflow.load(path, device="cpu")
    assert loaded.config.decoder == "gru" and loaded.config.grid_size == (512, 512, 40)
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in gru.state_dict().items())

    path = reference_style_checkpoint("deltaflow_lb_small_5f", lb, tmp_path / "ta.ckpt", {"decoder_option": "time_aware"})
    other = deltaflow.load(path, device="cpu")
    assert other.config.decoder == "mlp" and "decoder_option 'time_aware'" in other.weights.report()


def test_reference_grid_mismatch_and_user_configs_stay_strict(tmp_path, fixtures_dir):
    from tests.models.reference_ckpt import reference_style_checkpoint

    lb = deltaflow.load(fixtures_dir / "deltaflow_lb_small_5f" / "reference.ckpt", device="cpu")
    path = reference_style_checkpoint("deltaflow_lb_small_5f", lb, tmp_path / "g.ckpt", {"grid_feature_size": [512, 512, 32]})
    with pytest.raises(CheckpointError, match=r"grid_feature_size \[512, 512, 32\] disagrees .*\[512, 512, 40\]"):
        deltaflow.load(path, device="cpu")
    # A config a user writes keeps the divisibility check and its hint.
    from deltaflow.models.registry import build_config

    with pytest.raises(ConfigError, match="not divisible by 16.*allow_indivisible_grid"):
        build_config(lb.config.model_dump() | {"allow_indivisible_grid": False})
    with pytest.raises(ConfigError, match="ego_precision"):
        deltaflow.load(fixtures_dir / "deltaflow_lb_small_5f" / "reference.ckpt", device="cpu", ego_precision="float32")


def test_weights_are_explicit(caplog, fixtures_dir):
    import logging

    with caplog.at_level(logging.INFO, logger="deltaflow"):
        preset = deltaflow.load("deltaflow-cpu-small", device="cpu")
    assert preset.weights is None
    lines = [r.getMessage() for r in caplog.records if r.name == "deltaflow"]
    assert len(lines) == 1 and "random initialisation" in lines[0]
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="deltaflow"):
        model = deltaflow.load(fixtures_dir / "deltaflow_small_5f" / "reference.ckpt", device="cpu")
    assert model.weights.format == "reference" and model.weights.epoch is not None
    assert any("OpenSceneFlow reference checkpoint (deltaflow)" in r.getMessage() for r in caplog.records)


def test_cuda_device_without_cuda_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ValueError, match=r"device 'cuda'.*no usable CUDA device; devices here: cpu"):
        deltaflow.load("deltaflow-cpu-small", device="cuda")
    with pytest.raises(ValueError, match="not a device name"):
        deltaflow.load("deltaflow-cpu-small", device="gpu0")
