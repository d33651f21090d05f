"""SSF: the reference's state-dict layout (strict load of every entry of ../shared/fixtures/ssf_state_dict_keys.tsv),
the union voxel set and its (b, z, y, x) order, the VFE on a hand-computed case (dummy points, max scatter,
zeroed rows), the head-offset indexing of the reference, output rows, batching, the preset and reference
checkpoints. Parity with the reference's own outputs is judged on fixtures kept outside this repository."""
import csv

import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.blocks.scatter_vfe import DynamicScatterVFE, FrameVoxels, union_voxels
from deltaflow.models.blocks.sparse_unet import reduce_channel
from deltaflow.models.checkpoint import load_state_strict
from deltaflow.models.networks.ssf import SSF, SSFConfig, head_offsets
from deltaflow.models.reference import published_matches
from tests.conftest import FIXTURES
from tests.models.test_deflow import (  # noqa: F401 - one_thread: fixture
    SMALL_RANGE, batch_of, make_pair, n_params, one_thread, randomize_batchnorm)

pytestmark = pytest.mark.usefixtures("one_thread")
KEYS_TSV = FIXTURES / "ssf_state_dict_keys.tsv"
DTYPES = {"float32": torch.float32, "int64": torch.int64}


def reference_state_dict(seed=0) -> dict[str, torch.Tensor]:
    """Every entry of the reference checkpoint's state dict (``model.`` prefix), its shape and dtype, random
    values (positive running variances)."""
    if not KEYS_TSV.exists():
        pytest.skip(f"{KEYS_TSV} not found: this test needs ../shared beside the clone (or DELTAFLOW_SHARED)")
    g = torch.Generator().manual_seed(seed)
    state = {}
    with open(KEYS_TSV) as f:
        for row in csv.DictReader(f, delimiter="\t"):
            shape = tuple(int(s) for s in row["shape"].strip("[]").split(",") if s.strip())
            dtype = DTYPES[row["dtype"]]
            if dtype == torch.int64:
                state[row["name"]] = torch.randint(0, 1000, shape, generator=g)
            elif row["name"].endswith("running_var"):
                state[row["name"]] = 0.5 + torch.rand(shape, generator=g)
            else:
                state[row["name"]] = 0.1 * torch.randn(shape, generator=g)
    assert len(state) == 252
    return state


def small_model(seed=0) -> SSF:
    torch.manual_seed(seed)
    return randomize_batchnorm(SSF(SSFConfig(point_cloud_range=SMALL_RANGE)), seed).eval()


def test_parameter_count_and_config_of_the_reference():
    model = SSF()
    assert n_params(model) == 38_842_019 and len(model.state_dict()) == 252
    c = model.config
    assert c.grid_size == (512, 512, 1) and c.voxel_size == (0.2, 0.2, 6.0) and c.num_frames == 2
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert len(bns) == 41 and {(m.eps, m.momentum) for m in bns} == {(1e-3, 0.01)}
    with pytest.raises(ValueError, match="two-frame method"):
        SSFConfig(num_frames=3)


def test_strict_load_of_every_reference_entry():
    state = reference_state_dict()
    model = SSF()
    own = model.state_dict()
    prefix_free = {k[len("model."):]: v for k, v in state.items()}
    assert {k: (tuple(v.shape), v.dtype) for k, v in own.items()} == \
        {k: (tuple(v.shape), v.dtype) for k, v in prefix_free.items()}
    load_state_strict(model, prefix_free, "ssf_state_dict_keys.tsv")
    for k, v in model.state_dict().items():
        assert torch.equal(v, prefix_free[k]), k


def test_reference_checkpoint_loads_with_no_override(tmp_path):
    from omegaconf import OmegaConf

    state = reference_state_dict(seed=1)
    target = {"_target_": "src.models.SSF", "backbone_option": "simplesparse_unet", "decoder_option": "linear",
              "voxel_size": [0.2, 0.2, 6], "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3],
              "grid_feature_size": [512, 512, 1]}
    cfg = OmegaConf.create({"model": {"name": "ssf", "target": target}, "voxel_size": [0.2, 0.2, 6],
                            "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3]})
    path = tmp_path / "ssf_best.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": {"cfg": cfg}, "epoch": 24}, path)
    model = deltaflow.load(path, device="cpu")
    assert isinstance(model, SSF) and model.weights.reference_model == "ssf" and model.weights.epoch == 24
    assert torch.equal(model.backbone.merge_layer6[0].weight, state["model.backbone.merge_layer6.0.weight"])
    assert published_matches(model.config) == ["SSF AV2 leaderboard (2 frames, 0.2 m pillars, ±51.2 m, 512×512×1)"]


def test_reference_grid_feature_size_rules():
    from deltaflow.models.reference import ssf_from_reference

    base = {"voxel_size": [0.2, 0.2, 6], "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3]}
    quirks: list[str] = []
    assert ssf_from_reference({**base, "grid_feature_size": [512, 512, 1]}, {}, quirks)["name"] == "ssf"
    assert quirks == []
    # z from a global voxel size of 0.2 m: no effect on a one-cell-high grid, noted
    ssf_from_reference({**base, "grid_feature_size": [512, 512, 30]}, {}, quirks)
    assert len(quirks) == 1 and "no effect" in quirks[0]
    with pytest.raises(ValueError, match="does not match its voxels"):
        ssf_from_reference({**base, "grid_feature_size": [1024, 1024, 1]}, {}, [])
    with pytest.raises(ValueError, match="three entries"):
        ssf_from_reference({**base, "grid_feature_size": [512, 512]}, {}, [])
    with pytest.raises(ValueError, match="decoder_option"):
        ssf_from_reference({**base, "grid_feature_size": [512, 512, 1], "decoder_option": "gru"}, {}, [])


def test_union_voxels_sorted_by_batch_z_y_x_and_points_kept_in_row_order():
    # Grid 64×64×1 of 0.2 m pillars over ±6.4 m: cell = floor((p + 6.4) / 0.2).
    def at(ix, iy):
        return [ix * 0.2 - 6.4 + 0.05, iy * 0.2 - 6.4 + 0.05, 0.0]

    pc0 = torch.tensor([at(1, 5), at(3, 2), at(40, 2), [9.0, 0.0, 0.0], at(3, 2), at(7, 7)])
    batch0 = torch.tensor([0, 0, 1, 1, 1, 1])
    ground0 = torch.tensor([False, False, False, False, False, True])
    pc1 = torch.tensor([at(2, 5), at(3, 2)])
    batch1 = torch.tensor([0, 1])
    u = union_voxels([pc0, pc1], [batch0, batch1], [ground0, None], (0.2, 0.2, 6.0), SMALL_RANGE, (64, 64, 1))
    # (b, z, y, x) order: within a sample y before x, so (y 2, x 3) precedes (y 5, x 1)
    expected = [[0, 0, 2, 3], [0, 0, 5, 1], [0, 0, 5, 2], [1, 0, 2, 3], [1, 0, 2, 40]]
    assert u.coords.tolist() == expected and u.spatial_shape == (1, 64, 64)
    # out-of-range (row 3) and ground (row 5) points are left out; the rest stay in row order
    assert u.frames[0].rows.tolist() == [0, 1, 2, 4]
    assert u.frames[0].voxel.tolist() == [1, 0, 4, 3]
    assert u.frames[1].rows.tolist() == [0, 1] and u.frames[1].voxel.tolist() == [2, 3]


def hand_vfe() -> DynamicScatterVFE:
    """Layer 1 copies the 9 inputs (BN the identity), layer 2 gives channel k < 9 the point feature k and
    channel 9 + k the voxel max k minus the point feature k (so the order [point | voxel max] shows)."""
    vfe = DynamicScatterVFE((0.2, 0.2, 6.0), SMALL_RANGE).eval()
    with torch.no_grad():
        for layer in vfe.vfe_layers:
            layer.linear.weight.zero_()
            layer.norm.running_mean.zero_()
            layer.norm.running_var.fill_(1 - layer.norm.eps)   # (x − 0) / sqrt(1 − eps + eps) = x
            layer.norm.weight.fill_(1.0)
            layer.norm.bias.zero_()
        w1, w2 = vfe.vfe_layers[0].linear.weight, vfe.vfe_layers[1].linear.weight
        for k in range(9):
            w1[k, k] = 1.0
            w2[k, k] = 1.0
            w2[9 + k, 32 + k], w2[9 + k, k] = 1.0, -1.0
    return vfe


def test_vfe_by_hand_dummy_points_max_scatter_and_zeroed_rows():
    vfe = hand_vfe()
    # Union voxels [b, z, y, x] on the ±6.4 m grid: A (y 32, x 32) centre (0.1, 0.1, 0); B (y 32, x 33)
    # centre (0.3, 0.1, 0); C (y 33, x 32), holding none of this frame's points.
    coords = torch.tensor([[0, 0, 32, 32], [0, 0, 32, 33], [0, 0, 33, 32]])
    pts = torch.tensor([[0.05, 0.02, 1.0], [0.25, 0.05, 2.0], [0.15, 0.12, -1.0]])
    frame = FrameVoxels(torch.arange(3), pts, torch.tensor([0, 1, 0]))
    x, voxel, empty = vfe.decorate(frame, coords)
    # one dummy point, at C's centre, listed first
    assert empty.tolist() == [2] and voxel.tolist() == [2, 0, 1, 0]
    expected_inputs = torch.tensor([
        [0.1, 0.3, 0.0, 0, 0, 0, 0, 0, 0],                                   # dummy: its voxel's centre
        [0.05, 0.02, 1.0, -0.05, -0.05, 1.0, -0.05, -0.08, 1.0],             # A mean (0.1, 0.07, 0)
        [0.25, 0.05, 2.0, 0, 0, 0, -0.05, -0.05, 2.0],                       # B: alone in its voxel
        [0.15, 0.12, -1.0, 0.05, 0.05, -1.0, 0.05, 0.02, -1.0]])
    assert torch.allclose(x, expected_inputs, atol=1e-6)
    out = vfe(frame, coords)
    assert out.shape == (3, 32)
    relu_max_a = torch.tensor([0.15, 0.12, 1.0, 0.05, 0.05, 1.0, 0.05, 0.02, 1.0])
    relu_max_b = torch.tensor([0.25, 0.05, 2.0, 0, 0, 0, 0, 0, 2.0])
    assert torch.allclose(out[0, :9], relu_max_a, atol=1e-6)
    assert torch.allclose(out[1, :9], relu_max_b, atol=1e-6)
    # channel 9 + k: max over A's points of (voxel max − own value) = max − min of the layer-1 feature k
    spread_a = torch.tensor([0.10, 0.10, 1.0, 0.05, 0.05, 1.0, 0.05, 0.02, 1.0])
    assert torch.allclose(out[0, 9:18], spread_a, atol=1e-6)
    assert torch.count_nonzero(out[1, 9:18]) == 0            # one point: nothing above its own value
    assert torch.count_nonzero(out[2]) == 0                  # the dummy's voxel: zeroed
    assert torch.count_nonzero(out[:, 18:]) == 0


def test_head_offsets_are_indexed_by_the_voxel_row():
    own = torch.arange(12, dtype=torch.float32).view(4, 3)       # offsets of points 0..3
    # point r sits in voxel voxel[r]; it gets the offset of *point* voxel[r]
    got = head_offsets(own, torch.tensor([2, 0, 2, 1]), num_voxels=3)
    assert torch.equal(got, own[[2, 0, 2, 1]])
    # more voxels than points: zero-padded rows
    got = head_offsets(own[:2], torch.tensor([4, 1]), num_voxels=5)
    assert torch.equal(got, torch.tensor([[0.0, 0, 0], [3, 4, 5]]))


def test_forward_uses_the_reference_offsets_and_predicts_every_point_of_p_t_minus_1():
    model = small_model()
    frames, poses, grounds = make_pair(n0=500, n1=700)
    with torch.no_grad():
        out = model(frames_from_numpy(frames, poses, grounds, 2))
    assert out.flow_total.shape == (500, 3) and torch.isfinite(out.flow_total).all()
    e = out.extras
    rows = e["point_rows"]
    # the points the network sees: not ground, inside the box (in P_t's ego frame), in row order
    moved = model.ego_compensation(frames_from_numpy(frames, poses, grounds, 2)).points[0].numpy()
    inside = ~grounds[0] & (np.abs(moved[:, :2]) < 6.4).all(1) & (np.abs(moved[:, 2]) < 3.0)
    assert rows.tolist() == np.nonzero(inside)[0].tolist()
    assert torch.equal(out.in_range, torch.from_numpy(inside))
    # the rest get ego flow only
    assert torch.count_nonzero(out.flow_residual[~out.in_range]) == 0
    assert torch.equal(out.flow_total[~out.in_range], out.flow_ego[~out.in_range])
    # the head's offsets: the offset of the point whose row equals the voxel's row, not the point's own
    coords = e["voxel_coors_bzyx"]
    pts = torch.from_numpy(moved[inside])
    cell_x, cell_y = (torch.floor((pts[:, d] + 6.4) / 0.2).long() for d in (0, 1))
    voxel = torch.searchsorted(coords[:, 2] * 64 + coords[:, 3], cell_y * 64 + cell_x)
    centre = torch.stack([coords[voxel, 3] * 0.2 - 6.3, coords[voxel, 2] * 0.2 - 6.3, torch.zeros(len(pts))], 1)
    own = pts - centre
    assert coords.shape[0] > len(pts)       # more voxels than points: the table is zero-padded
    table = torch.cat([own, torch.zeros(coords.shape[0] - len(pts), 3)])
    assert torch.allclose(e["decoder_point_offsets"], table[voxel], atol=1e-5)
    assert (voxel >= len(pts)).any() and not torch.allclose(e["decoder_point_offsets"], own, atol=1e-2)
    # the backbone keeps the union voxel set and order; each frame's rows of voxels it does not occupy are 0
    assert e["backbone_out_features"].shape == (coords.shape[0], 128) and e["vfe_features"].shape[1] == 64
    occupied0 = torch.zeros(coords.shape[0], dtype=torch.bool)
    occupied0[voxel] = True
    assert torch.count_nonzero(e["vfe_features"][~occupied0, :32]) == 0
    assert out.num_delta_voxels == coords.shape[0]


def test_batch_of_two_is_each_sample_alone_but_for_the_head_offsets():
    model = small_model(seed=1)
    a, b = make_pair(seed=1, n0=300, n1=350), make_pair(seed=2, n0=280, n1=310)
    with torch.no_grad():
        both = model(batch_of([a, b]))
        alone = [model(batch_of([s])) for s in (a, b)]
        for key in ("vfe_features", "backbone_out_features"):   # voxels sorted by sample first
            assert torch.allclose(both.extras[key], torch.cat([o.extras[key] for o in alone]), atol=1e-5)
        # The reference indexes the offsets of the whole batch's points by the voxel row in the whole batch,
        # so a batched sample's flow differs from its flow alone; without the offsets it is the same.
        assert not torch.allclose(both.flow_total, torch.cat([o.flow_total for o in alone]), atol=1e-4)
        model.head.offset_encoder.weight.zero_()
        both = model(batch_of([a, b])).flow_total
        alone = torch.cat([model(batch_of([s])).flow_total for s in (a, b)])
    assert torch.allclose(both, alone, atol=1e-5)


def test_torch_engine_equals_spconv_on_the_backbone():
    pytest.importorskip("spconv.pytorch", reason="spconv not installed (test extra)")
    import warnings

    from deltaflow.ops.backend import using_backend

    model = small_model(seed=2)
    frames, poses, grounds = make_pair(n0=900, n1=900)
    batch = frames_from_numpy(frames, poses, grounds, 2)
    outs = {}
    with torch.no_grad():
        for name in ("torch", "spconv"):   # spconv's CPU build: one thread only (the module fixture)
            with using_backend(name), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                outs[name] = model(batch)
    assert torch.allclose(outs["torch"].extras["backbone_out_features"],
                          outs["spconv"].extras["backbone_out_features"], atol=1e-5)
    assert torch.allclose(outs["torch"].flow_total, outs["spconv"].flow_total, atol=1e-5)


def test_reduce_channel_sums_adjacent_pairs():
    x = torch.tensor([[1.0, 2.0, 10.0, 20.0]])
    assert reduce_channel(x, 2).tolist() == [[3.0, 30.0]]


def test_preset_builds_random_weights_on_cpu_and_runs():
    model = deltaflow.load("ssf", device="cpu")
    assert isinstance(model, SSF) and model.weights is None and model.device.type == "cpu"
    assert model.config.grid_size == (512, 512, 1) and not model.training
    frames, poses, grounds = make_pair(n0=400, n1=450)
    flow = model.predict(frames, poses, grounds)
    assert flow.shape == (400, 3) and np.isfinite(flow).all()
