"""DeFlow: parameter count and layout of the reference, pseudo-image scatter/gather, frame roles,
batching, two-frame validation, reference-style checkpoints."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.config import ConfigError
from deltaflow.data.batch import Frames, offsets_from_counts
from deltaflow.geometry import ego_flow, relative_pose, se3_from_rt
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.checkpoint import CheckpointError
from deltaflow.models.networks.deflow import DeFlow, DeFlowConfig
from deltaflow.models.blocks.pillars import gather_pillars
from tests.models.reference_ckpt import reference_style_checkpoint

SMALL_RANGE = (-6.4, -6.4, -3.0, 6.4, 6.4, 3.0)   # 64×64 pseudo-image of 0.2 m pillars
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def one_thread():
    # On a shared 2-core machine two torch threads contend; the small convs run several times faster on one.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def n_params(model):
    return sum(p.numel() for p in model.parameters())


def yaw_pose(yaw_deg, t):
    a = np.deg2rad(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return se3_from_rt(R, np.asarray(t, dtype=np.float64))


def make_pair(seed=0, n0=600, n1=650):
    """P_t−1, P_t (each in its own ego frame, some points outside ±6.4 m), poses, ground masks."""
    rng = np.random.default_rng(seed)
    pc0 = rng.uniform([-8, -8, -2], [8, 8, 2], size=(n0, 3)).astype(np.float32)
    pc1 = rng.uniform([-8, -8, -2], [8, 8, 2], size=(n1, 3)).astype(np.float32)
    poses = [yaw_pose(1.5, [10.0, 5.0, 0.1]), yaw_pose(2.0, [10.6, 5.1, 0.1])]
    grounds = [rng.random(n0) < 0.1, rng.random(n1) < 0.1]
    return [pc0, pc1], poses, grounds


def batch_of(samples):
    """One Frames holding several (frames, poses, grounds) samples, concatenated with offsets."""
    singles = [frames_from_numpy(f, p, g, 2) for f, p, g in samples]
    return Frames(
        points=[torch.cat([s.points[f] for s in singles]) for f in range(2)],
        offsets=[offsets_from_counts([len(s.points[f]) for s in singles]) for f in range(2)],
        poses=torch.cat([s.poses for s in singles]),
        ground_mask=[torch.cat([s.ground_mask[f] for s in singles]) for f in range(2)],
    )


def randomize_batchnorm(model, seed=0):
    """Random affine parameters and running statistics, so that eval-mode outputs are not trivial."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            n = m.num_features
            m.weight.data = 0.5 + torch.rand(n, generator=g)
            m.bias.data = 0.2 * torch.randn(n, generator=g)
            m.running_mean = 0.1 * torch.randn(n, generator=g)
            m.running_var = 0.5 + torch.rand(n, generator=g)
    return model


def test_parameter_count_equals_reference():
    assert n_params(DeFlow()) == 6_891_939          # issue 7 / SPEC §2


def test_config_defaults_and_validation():
    c = DeFlowConfig()
    assert c.grid_size == (512, 512, 1) and c.num_iters == 4
    with pytest.raises(ValueError, match="two-frame method"):
        DeFlowConfig(num_frames=5)
    with pytest.raises(ValueError, match="span the z range"):
        DeFlowConfig(voxel_size=(0.2, 0.2, 0.2))
    with pytest.raises(ValueError, match="not divisible by 8"):
        DeFlowConfig(point_cloud_range=(-51.0, -51.2, -3.0, 51.0, 51.2, 3.0))
    with pytest.raises(ConfigError, match="two-frame method"):
        deltaflow.load("deflow-local", device="cpu", num_frames=3)


def test_pseudo_image_holds_each_pillar_mean_feature_at_row_y_column_x():
    model = randomize_batchnorm(DeFlow(DeFlowConfig(point_cloud_range=SMALL_RANGE))).eval()
    # Two points in one pillar, one in another; identity poses: P_t−1 is used as given.
    pts = torch.tensor([[1.13, -2.31, 0.5], [1.05, -2.39, -1.0], [-6.3, 6.3, 2.9]])
    enc = model.embedder
    vox, rows, pfeat, vfeat = enc(pts, torch.zeros(3, dtype=torch.long), None)
    image = enc.pseudo_image(vox.voxel_coords, vfeat, 1)
    assert image.shape == (1, 32, 64, 64)
    # Hand-computed pillars: column = floor((x + 6.4) / 0.2), row = floor((y + 6.4) / 0.2).
    col, row = int(np.floor((1.13 + 6.4) / 0.2)), int(np.floor((-2.31 + 6.4) / 0.2))
    assert (col, row) == (37, 20)
    # Decoration by hand: [p, p − pillar mean, p − pillar centre] with centre (x, y) = c·0.2 − 6.4 + 0.1, z 0.
    p = pts[:2].double()
    centre = torch.tensor([col * 0.2 - 6.3, row * 0.2 - 6.3, 0.0], dtype=torch.float64)
    dec = torch.cat([p, p - p.mean(0), p - centre], dim=1).float()
    expected = enc.feature_net.pfn_layers[0](dec).mean(0)
    assert torch.allclose(image[0, :, row, col], expected, atol=1e-5)
    assert torch.allclose(image[0, :, 63, 0], enc.feature_net.pfn_layers[0](
        torch.tensor([[-6.3, 6.3, 2.9, 0, 0, 0, -6.3 + 6.3, 6.3 - 6.3, 2.9]])).squeeze(0), atol=1e-5)
    occupied = image.abs().sum(1)[0] > 0
    assert int(occupied.sum()) == 2
    # The sparse gather reads the same columns back (kept points are listed pillar by pillar).
    assert rows.tolist() == [2, 0, 1]
    assert torch.equal(gather_pillars(image, vox.point_coords), image[0, :, [63, row, row], [0, col, col]].T)


def test_frame_roles_and_swapping_the_frames_changes_the_output():
    model = randomize_batchnorm(DeFlow(DeFlowConfig(point_cloud_range=SMALL_RANGE))).eval()
    frames, poses, grounds = make_pair(n0=600, n1=600)
    seen = {}
    model.backbone.register_forward_hook(lambda m, inp, out: seen.update(images=inp))
    flow = model.predict(frames, poses, grounds)
    # The U-Net's first input is P_t−1 moved into the ego frame of P_t; its second is P_t.
    T = relative_pose(poses[1], poses[0])
    moved0 = (frames[0].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    for img, pts, ground in ((seen["images"][0], moved0, grounds[0]), (seen["images"][1], frames[1], grounds[1])):
        keep = ~ground & (np.abs(pts[:, :2]) < 6.4).all(1) & (np.abs(pts[:, 2]) < 3)
        cells = {(int(np.floor((y + 6.4) / 0.2)), int(np.floor((x + 6.4) / 0.2))) for x, y, _ in pts[keep]}
        occupied = {tuple(rc) for rc in torch.nonzero(img[0].abs().sum(0) > 0).tolist()}
        assert occupied == cells
    swapped = model.predict(frames[::-1], poses[::-1], grounds[::-1])
    assert flow.shape == swapped.shape == (600, 3)
    assert np.abs(flow - swapped).max() > 1e-3


def test_output_rows_ground_and_out_of_range_points_get_ego_flow_only():
    model = randomize_batchnorm(DeFlow(DeFlowConfig(point_cloud_range=SMALL_RANGE))).eval()
    frames, poses, grounds = make_pair(n0=500, n1=700)
    with torch.no_grad():
        out = model(frames_from_numpy(frames, poses, grounds, 2))
    assert out.flow_total.shape == (500, 3)
    ego = ego_flow(relative_pose(poses[1], poses[0]), frames[0].astype(np.float64))
    assert np.abs(out.flow_ego.numpy() - ego).max() < 1e-6
    T = relative_pose(poses[1], poses[0])
    moved0 = frames[0].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    expected_in = ~grounds[0] & (moved0[:, :2] >= -6.4).all(1) & (moved0[:, :2] < 6.4).all(1)
    assert np.array_equal(out.in_range.numpy(), expected_in)
    outside = ~out.in_range.numpy()
    assert outside.sum() > 50 and np.all(out.flow_residual.numpy()[outside] == 0)
    assert np.abs(out.flow_residual.numpy()[~outside]).max() > 0
    assert torch.allclose(out.flow_total, out.flow_ego + out.flow_residual)


def test_batched_samples_equal_single_samples():
    model = randomize_batchnorm(DeFlow(DeFlowConfig(point_cloud_range=SMALL_RANGE))).eval()
    a, b = make_pair(seed=1, n0=300, n1=350), make_pair(seed=2, n0=420, n1=380)
    with torch.no_grad():
        both = model(batch_of([a, b])).flow_total.numpy()
    assert np.allclose(both[:300], model.predict(*a), atol=1e-5)
    assert np.allclose(both[300:], model.predict(*b), atol=1e-5)


def test_forward_rejects_more_frames():
    model = DeFlow(DeFlowConfig(point_cloud_range=SMALL_RANGE)).eval()
    frames, poses, grounds = make_pair()
    batch = frames_from_numpy(frames[:1] + frames, poses[:1] + poses, None, 3)
    with pytest.raises(ValueError, match="deflow is a two-frame method"):
        model(batch)


def test_reference_deflow_checkpoint_loads_strictly(tmp_path, fixtures_dir):
    torch.manual_seed(0)
    src = randomize_batchnorm(DeFlow(DeFlowConfig(point_cloud_range=SMALL_RANGE))).eval()
    small = {"point_cloud_range": list(SMALL_RANGE), "grid_feature_size": [64, 64, 1]}   # the trainer's form
    model = deltaflow.load(reference_style_checkpoint("deflow_2f", src, tmp_path / "deflow.ckpt", small), device="cpu")
    assert isinstance(model, DeFlow) and model.config.point_cloud_range == SMALL_RANGE
    assert "three-entry form" in model.weights.report()
    frames, poses, grounds = make_pair()
    assert np.array_equal(model.predict(frames, poses, grounds), src.predict(frames, poses, grounds))
    # The constructor's two-entry form (rows, columns) loads too, without a quirk note.
    two = deltaflow.load(reference_style_checkpoint("deflow_2f", src, tmp_path / "two.ckpt",
                                                    {**small, "grid_feature_size": [64, 64]}), device="cpu")
    assert "three-entry" not in two.weights.report()

    bad = {k: v for k, v in src.state_dict().items() if k != "head.gru.convq.bias"}
    bad["head.gru.convx.bias"] = torch.zeros(128)
    reference_style_checkpoint("deflow_2f", src, tmp_path / "bad.ckpt", small, state=bad)
    report = r"missing \(1\): head.gru.convq.bias[\s\S]*unexpected \(1\): head.gru.convx"
    with pytest.raises(CheckpointError, match=report):
        deltaflow.load(tmp_path / "bad.ckpt", device="cpu")
    for grid, message in (([512, 512], r"\[512, 512\] disagrees .*pseudo-image 64×64"),
                          ([64, 64, 2], r"\[64, 64, 2\] disagrees .*cells \[64, 64, 1\]"),
                          ([64, 64, 1, 1], "must have 2 .* or 3")):
        with pytest.raises(CheckpointError, match=message):
            deltaflow.load(reference_style_checkpoint("deflow_2f", src, tmp_path / "g.ckpt",
                                                      {**small, "grid_feature_size": grid}), device="cpu")


def test_reference_trainer_grid_of_a_non_square_pillar_grid_is_refused(tmp_path, fixtures_dir):
    rect = (-6.4, -3.2, -3.0, 6.4, 3.2, 3.0)                  # 64 × 32 pillars
    src = DeFlow(DeFlowConfig(point_cloud_range=rect))
    path = reference_style_checkpoint("deflow_2f", src, tmp_path / "r.ckpt",
                                      {"point_cloud_range": list(rect), "grid_feature_size": [64, 32, 1]})
    with pytest.raises(CheckpointError, match="non-square grid"):
        deltaflow.load(path, device="cpu")
    path = reference_style_checkpoint("deflow_2f", src, tmp_path / "r2.ckpt",
                                      {"point_cloud_range": list(rect), "grid_feature_size": [32, 64]})
    assert deltaflow.load(path, device="cpu").config.grid_size == (64, 32, 1)


def test_reference_deflow_with_linear_decoder_is_fastflow3d(tmp_path, fixtures_dir):
    from deltaflow.models.networks.fastflow3d import FastFlow3D, FastFlow3DConfig

    src = FastFlow3D(FastFlow3DConfig(point_cloud_range=SMALL_RANGE)).eval()
    target = {"decoder_option": "linear", "point_cloud_range": list(SMALL_RANGE), "grid_feature_size": [64, 64, 1],
              "num_iters": None}
    model = deltaflow.load(reference_style_checkpoint("deflow_2f", src, tmp_path / "ff.ckpt", target), device="cpu")
    assert isinstance(model, FastFlow3D) and "FastFlow3D head" in model.weights.report()


@pytest.mark.slow
def test_train_and_eval_commands_run_deflow(tmp_path, capsys):
    """`deltaflow train --preset deflow-local` (12.8 m pseudo-image, 1 epoch) on simulated logs, then
    `deltaflow eval --model` on the trained weights."""
    import json

    from deltaflow.cli.main import main
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.models.checkpoint import save_checkpoint
    from deltaflow.models.registry import build_config, build_model
    from deltaflow.sim import simulate_dataset

    simulate_dataset(tmp_path / "raw", num_logs=1, num_frames=4, seed=3, preset="tiny", progress=False)
    assert preprocess_av2(tmp_path / "raw", tmp_path / "data" / "train", progress=False).ok
    rc = main(["train", "--preset", "deflow-local", "--data", str(tmp_path / "data"),
               "model.point_cloud_range=[-6.4,-6.4,-3,6.4,6.4,3]", "data.val=train", "data.val_index=flow",
               "data.num_workers=0", "data.batch_size=1", "train.max_epochs=1", "train.accelerator=cpu",
               "train.devices=1", f"train.output_dir={tmp_path / 'runs'}", "train.run_name=df",
               "train.progress_bar=false"])
    assert rc == 0 and "val/dynamic_mean" in capsys.readouterr().out
    last = torch.load(tmp_path / "runs" / "df" / "checkpoints" / "last.ckpt", weights_only=False)
    assert last["global_step"] == 3
    # The trainer's checkpoint keeps the run config under hyper_parameters["config"]; rebuild the model
    # from it and store it in deltaflow's own format for `eval --model`.
    model = build_model(build_config(last["hyper_parameters"]["config"]["model"]))
    model.load_state_dict({k[len("model."):]: v for k, v in last["state_dict"].items()}, strict=True)
    path = save_checkpoint(model, tmp_path / "deflow-trained.pt")
    rc = main(["eval", str(tmp_path / "data" / "train"), "--model", str(path), "--device", "cpu", "--index", "flow",
               "--out", str(tmp_path / "ev"), "--no-bucket-table"])
    assert rc == 0
    res = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert res["num_frames"] == 3 and np.isfinite(res["threeway"]["mean"])
