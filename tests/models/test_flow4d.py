"""Flow4D: parameter count and layout of the reference, time axis in numeric order, reference checkpoints,
output contract, training step."""
import warnings

import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.config import ConfigError
from deltaflow.data.batch import FlowLabels
from deltaflow.losses import build_loss
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.checkpoint import CheckpointError
from deltaflow.models.blocks.residual_flow import EgoCompensation
from deltaflow.models.networks.flow4d import Flow4D, Flow4DConfig
from deltaflow.ops.voxelize import voxelize
from tests.models.reference_ckpt import reference_style_checkpoint

SMALL_GRID = dict(voxel_size=(0.4, 0.4, 0.4), point_cloud_range=(-12.8, -12.8, -3.2, 12.8, 12.8, 3.2))  # 64×64×16


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These inputs are tiny: one thread is faster than OpenMP's start-up and, on a shared CPU, not 100×
    slower when other processes hold the cores (measured: 0.08 s vs 0.3–17 s per forward at 2 threads)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


def n_params(model):
    return sum(p.numel() for p in model.parameters())


def reference_blocks(m=16, c_in=16, c_out=16):
    """(name, in, mid, out, pool kernel) of the reference ``Network_4D`` (flow4d_module.py, read by hand)."""
    xyz, xy = (2, 2, 2, 1), (2, 2, 1, 1)
    return [
        ("STDB_1_1_1", c_in, m, m, None), ("STDB_1_1_2", m, m, 2 * m, xyz),
        ("STDB_2_1_1", 2 * m, 2 * m, 2 * m, None), ("STDB_2_1_2", 2 * m, 2 * m, 4 * m, xyz),
        ("STDB_3_1_1", 4 * m, 4 * m, 4 * m, None), ("STDB_3_1_2", 4 * m, 4 * m, 4 * m, xyz),
        ("STDB_4_1_1", 4 * m, 4 * m, 4 * m, None), ("STDB_4_1_2", 4 * m, 4 * m, 4 * m, xy),
        ("STDB_5_1_1", 4 * m, 4 * m, 4 * m, None), ("STDB_5_1_2", 4 * m, 4 * m, 4 * m, None),
        ("STDB_4_2_1", 8 * m, 8 * m, 4 * m, None), ("STDB_3_2_1", 8 * m, 8 * m, 4 * m, None),
        ("STDB_2_2_1", 8 * m, 4 * m, 4 * m, None), ("STDB_1_2_1", 4 * m, 2 * m, c_out, None),
    ]


def reference_inverse_convs(m=16):
    return [("up_subm_5", 4 * m, 4 * m, (2, 2, 1, 1)), ("up_subm_4", 4 * m, 4 * m, (2, 2, 2, 1)),
            ("up_subm_3", 4 * m, 4 * m, (2, 2, 2, 1)), ("up_subm_2", 4 * m, 2 * m, (2, 2, 2, 1))]


def test_parameter_count_equals_reference():
    model = Flow4D()
    assert n_params(model) == 4_603_059                      # SPEC §2 / issue 7
    # By hand from the reference blocks: convs 27·i·m + 3·i·m + (2m+i)·m + 30·m² + 3m·o, 6 BNs, pooling.
    block = sum(30 * i * mid + (2 * mid + i) * mid + 30 * mid * mid + 3 * mid * o + 2 * (5 * mid + o)
                + (np.prod(pool) * o * o if pool else 0) for _, i, mid, o, pool in reference_blocks())
    inverse = sum(np.prod(k) * i * o for _, i, o, k in reference_inverse_convs())
    assert n_params(model.network_4D) == block + inverse == 4_601_664
    assert n_params(model.embedder_4D) == 9 * 16 + 2 * 16    # PFN Linear(9→16) + BN
    assert n_params(model.pointhead_3D) == 32 * 32 + 32 + 2 * 32 + 32 * 3 + 3
    # Frames live on the sparse time axis: no weight depends on num_frames.
    assert n_params(Flow4D(Flow4DConfig(num_frames=15))) == 4_603_059


def test_activation_and_batchnorm_as_reference():
    block = Flow4D().network_4D.STDB_1_1_1
    assert isinstance(block.act, torch.nn.LeakyReLU) and block.act.negative_slope == 0.01
    assert block.bn_s_1.eps == 1e-5 and block.bn_s_1.momentum == 0.1
    assert torch.equal(block.bn_fusion_2.weight, torch.ones(16))
    assert torch.equal(block.bn_fusion_2.bias, torch.zeros(16))


@pytest.mark.parametrize("overrides, message", [
    ({"num_frames": 1}, "num_frames must be ≥ 2"),
    ({"point_cloud_range": (-50.0, -50.0, -3.2, 50.0, 50.0, 3.2)}, "grid size on x is 500, not divisible by 16"),
    ({"point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)}, "grid size on z is 30, not divisible by 8"),
    ({"model_sise": 8}, "unknown key"),
])
def test_config_validation_names_the_fix(overrides, message):
    with pytest.raises(ConfigError, match=message):
        deltaflow.load("flow4d-local", device="cpu", **overrides)


def scene(num_frames, n=400, seed=0, ego_step=0.5, box_step=0.0):
    """A world of two static walls and a box moving ``box_step`` m in y per frame, seen by an ego moving
    +``ego_step`` m in x per frame; each frame samples it afresh. Returns frames (own ego frame) and
    world_SE3_ego poses, oldest → newest."""
    rng = np.random.default_rng(seed)
    frames, poses = [], []
    for f in range(num_frames):
        wall1 = np.c_[rng.uniform(-10, 10, n), np.full(n, 6.0), rng.uniform(-1, 2, n)]
        wall2 = np.c_[np.full(n, 8.0), rng.uniform(-6, 6, n), rng.uniform(-1, 2, n)]
        box = rng.uniform([-3, -3, -1], [-1, -1, 1], (n // 2, 3)) + [0.0, box_step * f, 0.0]
        world = np.concatenate([wall1, wall2, box])
        pose = np.eye(4)
        pose[0, 3] = ego_step * f
        frames.append((world - pose[:3, 3]).astype(np.float32))
        poses.append(pose)
    return frames, poses


def small_model(num_frames=5, seed=0, model_size=4):
    """A small Flow4D whose BatchNorm statistics are those of ``scene`` (a fresh init's running stats,
    mean 0 / var 1, shrink the signal layer after layer until the 4D features are ~1e−5 and the output
    hardly depends on the input voxels)."""
    torch.manual_seed(seed)
    model = Flow4D(Flow4DConfig(num_frames=num_frames, model_size=model_size, **SMALL_GRID))
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.reset_running_stats()
            m.momentum = None                                # cumulative: one pass sets the batch statistics
    frames, poses = scene(num_frames, seed=99, box_step=0.5)
    with torch.no_grad():
        model.train()(frames_from_numpy(frames, poses, None, num_frames))
    return model.eval()


def test_frames_stacked_on_time_axis_in_numeric_order():
    """12 frames: time index f holds exactly frame f's voxels (the reference's string sort puts pch10
    next to pch1). Each frame is shifted by its own offset so that frames are distinguishable."""
    F = 12
    model = small_model(F)
    frames, poses = scene(F, n=150)
    frames = [p + np.array([0, 0.4 * f, 0], np.float32) for f, p in enumerate(frames)]
    batch = frames_from_numpy(frames, poses, None, F)
    with torch.no_grad():
        out = model(batch)
    coords = out.extras["coords_4d"]
    assert sorted(torch.unique(coords[:, -1]).tolist()) == list(range(F))
    moved = EgoCompensation(batch, "float64").points
    c = model.config
    total = 0
    for f in range(F):
        vox = voxelize(moved[f], batch.batch_index(f), c.voxel_size, c.point_cloud_range, c.grid_size)
        rows = coords[coords[:, -1] == f, :-1]
        assert torch.equal(rows, vox.voxel_coords), f"time index {f} does not hold frame {f}"
        total += vox.num_voxels
    assert out.num_delta_voxels == total == coords.shape[0]


def test_history_order_matters():
    """A box moving 1 m per frame: reversed history = a box coming from the other side."""
    model = small_model(5)
    frames, poses = scene(5, box_step=1.0)
    flow = model.predict(frames, poses)
    rev = model.predict(frames[:3][::-1] + frames[3:], poses[:3][::-1] + poses[3:])
    assert np.abs(flow - rev).max() > 1e-3
    # … and only the order, not a random draw: the same input gives the same output.
    assert np.array_equal(flow, model.predict(frames, poses))


def test_output_contract_ground_and_out_of_range_get_ego_flow():
    model = small_model(5)
    frames, poses = scene(5)
    frames[3] = np.concatenate([frames[3], [[50.0, 0.0, 0.0]]]).astype(np.float32)  # outside ±12.8 m
    ground = [np.zeros(len(p), bool) for p in frames]
    ground[3][:100] = True
    batch = frames_from_numpy(frames, poses, ground, 5)
    with torch.no_grad():
        out = model(batch)
    n = len(frames[3])
    assert out.flow_total.shape == out.flow_ego.shape == out.flow_residual.shape == (n, 3)
    assert out.offsets.tolist() == [0, n]
    # Ego moves +0.5 m/frame in x: a static point of P_{t−1} moves by (−0.5, 0, 0) in P_{t−1}'s frame.
    assert torch.allclose(out.flow_ego, torch.tensor([-0.5, 0.0, 0.0]).expand(n, 3), atol=1e-6)
    expect_in = np.ones(n, bool)
    expect_in[:100] = False
    expect_in[-1] = False
    assert np.array_equal(out.in_range.numpy(), expect_in)
    assert torch.equal(out.flow_residual[~out.in_range], torch.zeros(101, 3))
    assert torch.equal(out.flow_total, out.flow_ego + out.flow_residual)
    assert out.flow_residual[out.in_range].abs().sum() > 0


def test_empty_target_frame_and_all_out_of_range():
    model = small_model(3)
    frames, poses = scene(3)
    empty = list(frames)
    empty[1] = np.zeros((0, 3), np.float32)
    assert model.predict(empty, poses).shape == (0, 3)
    far = model.predict([f + 100 for f in frames], poses)
    assert np.allclose(far, [-0.5, 0.0, 0.0], atol=1e-6)


def reference_checkpoint(model, path, target=None):
    """The reference's own flow4d_5f checkpoint file with ``model``'s weights and its grid in ``model.target``."""
    c = model.config
    grid = {"voxel_size": list(c.voxel_size), "point_cloud_range": list(c.point_cloud_range),
            "num_frames": c.num_frames, "grid_feature_size": list(c.grid_size)}
    return reference_style_checkpoint("flow4d_5f", model, path, {**grid, **(target or {})})


def test_reference_checkpoint_round_trip(tmp_path, fixtures_dir):
    # The reference's Network_4D is always model_size 16; non-default BN statistics (a fresh init would not test them).
    model = small_model(5, seed=3, model_size=16)
    frames, poses = scene(5)
    path = reference_checkpoint(model, tmp_path / "flow4d_best.ckpt")
    again = deltaflow.load(path, device="cpu")
    assert isinstance(again, Flow4D) and again.config == model.config
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in model.state_dict().items())
    assert np.array_equal(again.predict(frames, poses), model.predict(frames, poses))


def test_reference_checkpoint_default_grid_and_errors(tmp_path, fixtures_dir):
    # The reference's config files never pass grid_feature_size: its constructor default 512×512×32 applies.
    full = Flow4D(Flow4DConfig(point_cloud_range=(-51.2, -51.2, -2.2, 51.2, 51.2, 4.2)))
    path = reference_checkpoint(full, tmp_path / "a.ckpt", {"grid_feature_size": None})
    loaded = deltaflow.load(path, device="cpu")
    assert loaded.config.point_cloud_range == (-51.2, -51.2, -2.2, 51.2, 51.2, 4.2)
    assert "constructor's default 512×512×32" in loaded.weights.report()

    model = small_model(5, model_size=16)
    path = reference_checkpoint(model, tmp_path / "b.ckpt", {"grid_feature_size": None})
    with pytest.raises(CheckpointError, match=r"grid_feature_size \[512, 512, 32\] disagrees .*grid \[64, 64, 16\]"):
        deltaflow.load(path, device="cpu")

    raw = torch.load(reference_checkpoint(model, tmp_path / "c.ckpt"), weights_only=False)
    del raw["state_dict"]["model.network_4D.STDB_3_1_2.pool.weight"]
    raw["state_dict"]["model.network_4D.up_subm_5.weight"] = torch.zeros(64, 2, 2, 2, 1, 64)
    torch.save(raw, tmp_path / "bad.ckpt")
    with pytest.raises(CheckpointError) as err:
        deltaflow.load(tmp_path / "bad.ckpt", device="cpu")
    msg = str(err.value)
    assert "missing (1): network_4D.STDB_3_1_2.pool.weight" in msg
    assert ("mis-shaped (1): network_4D.up_subm_5.weight checkpoint (64, 2, 2, 2, 1, 64) vs model "
            "(64, 2, 2, 1, 1, 64)") in msg


def test_preset_loads_and_predicts():
    from deltaflow.train.config import load_run_config

    run = load_run_config("flow4d-local")   # the reference's command: deflowLoss, lr 1e-3, 15 epochs
    assert (run.train.loss.name, run.train.lr, run.train.max_epochs, run.data.batch_size) == ("deflow", 1e-3, 15, 8)
    model = deltaflow.load("flow4d-local", device="cpu")
    assert model.config.grid_size == (512, 512, 32) and n_params(model) == 4_603_059 and not model.training
    frames, poses = scene(5, n=200)
    flow = model.predict(frames, poses)
    assert flow.shape == (len(frames[3]), 3) and np.isfinite(flow).all()


def test_training_step_updates_every_weight():
    torch.manual_seed(0)
    model = Flow4D(Flow4DConfig(num_frames=3, model_size=4, **SMALL_GRID)).train()
    frames, poses = scene(3)
    batch = frames_from_numpy(frames, poses, None, 3)
    n = len(frames[1])
    gt = torch.zeros(n, 3)
    gt[:, 0] = -0.5
    gt[-200:, 1] = 0.3                                       # the box moves: a dynamic object
    labels = FlowLabels(flow_total=gt, is_valid=torch.ones(n, dtype=torch.bool),
                        category=torch.where(torch.arange(n) >= n - 200, 1, 0),
                        instance=torch.zeros(n, dtype=torch.int64))
    loss_fn = build_loss({"name": "deflow"})
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(3):
        opt.zero_grad()
        loss = loss_fn(model(batch), labels, 0.1).total
        loss.backward()
        losses.append(loss.item())
        if not losses[1:]:
            no_grad = [k for k, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
            assert no_grad == []
        opt.step()
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


spconv = pytest.importorskip("spconv.pytorch", reason="spconv not installed (test extra)")


def test_4d_backbone_same_as_spconv_single_thread():
    """The whole 4D U-Net on the torch backend against spconv's 4D convs (CPU, one thread)."""
    from deltaflow.ops.backend import using_backend

    model = small_model(4, seed=1)
    frames, poses = scene(4, n=200)
    batch = frames_from_numpy(frames, poses, None, 4)
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = {}
        for name in ("torch", "spconv"):
            with using_backend(name), warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")
                results[name] = model(batch)
    finally:
        torch.set_num_threads(prev)
    a, b = results["torch"], results["spconv"]
    assert bool(a.in_range.all()) and a.flow_residual.abs().mean() > 0.1
    assert torch.allclose(a.flow_residual, b.flow_residual, atol=1e-5)


@pytest.mark.slow
def test_train_and_eval_commands_on_simulated_logs(tmp_path, capsys, simulated_training_data):
    """``deltaflow train --preset flow4d-local`` (small grid) then ``deltaflow eval --model`` its checkpoint."""
    from deltaflow.cli.main import main

    rc = main([
        "train", "--preset", "flow4d-local", "--data", str(simulated_training_data),
        "model.num_frames=3", "model.model_size=4", "model.voxel_size=[0.4, 0.4, 0.4]",
        "model.point_cloud_range=[-38.4, -38.4, -3.2, 38.4, 38.4, 3.2]",
        "data.val=train", "data.val_index=flow", "data.num_workers=0", "data.batch_size=1", "train.max_epochs=1",
        "train.accelerator=cpu", "train.devices=1", f"train.output_dir={tmp_path / 'runs'}", "train.run_name=f4d",
        "train.progress_bar=false",
    ])
    assert rc == 0
    assert "best checkpoint:" in capsys.readouterr().out
    raw = torch.load(tmp_path / "runs" / "f4d" / "checkpoints" / "last.ckpt", weights_only=False)
    # The trainer keeps the run config under hyper_parameters["config"]; rebuilt here by hand (not through
    # deltaflow.load) so that this test checks Flow4D, not the Lightning-checkpoint reader.
    from deltaflow.models.checkpoint import load_state_strict, save_checkpoint
    from deltaflow.models.registry import build_config, build_model

    model = build_model(build_config(raw["hyper_parameters"]["config"]["model"]))
    assert isinstance(model, Flow4D) and model.config.model_size == 4 and model.config.num_frames == 3
    load_state_strict(model, {k[6:]: v for k, v in raw["state_dict"].items() if k.startswith("model.")}, "last.ckpt")
    path = save_checkpoint(model, tmp_path / "flow4d.pt")
    rc = main(["eval", str(simulated_training_data / "train"), "--model", str(path), "--device", "cpu", "--index", "flow",
               "--no-bucket-table"])
    assert rc == 0
    assert "EPE" in capsys.readouterr().out
