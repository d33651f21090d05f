"""VoteFlow: the reference's state-dict layout (names and shapes written out from its code), its checkpoints
loading as they are, the pillar order, the vote and its pooling on a hand-made scene, output rows, batching,
training padding, gradients and the preset. Parity with the reference's own outputs is judged on fixtures kept
outside this repository."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.checkpoint import load_state_strict
from deltaflow.models.networks.voteflow import PillarTable, VoteFlow, VoteFlowConfig
from deltaflow.models.reference import published_matches, voteflow_from_reference
from deltaflow.ops.voxelize import voxelize
from tests.models.test_deflow import (  # noqa: F401 - one_thread: fixture
    SMALL_RANGE, batch_of, make_pair, n_params, one_thread, randomize_batchnorm)

pytestmark = pytest.mark.usefixtures("one_thread")
PILLARS = (0.2, 0.2, 6.0)
REFERENCE_TARGET = {"_target_": "src.models.VoteFlow", "using_voting": True, "nframes": 1, "m": 8, "n": 128,
                    "input_channels": 32, "output_channels": 64, "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3],
                    "voxel_size": [0.2, 0.2, 6], "grid_feature_size": [512, 512], "decoder_layers": 1,
                    "use_ball_query": False, "vol_conv_hidden_dim": 16}


def _bn(prefix, c):
    return [(f"{prefix}.weight", (c,)), (f"{prefix}.bias", (c,)), (f"{prefix}.running_mean", (c,)),
            (f"{prefix}.running_var", (c,)), (f"{prefix}.num_batches_tracked", ())]


def reference_shapes(decoder_layers=1) -> list[tuple[str, tuple[int, ...]]]:
    """Every state-dict entry of the reference ``VoteFlow`` (defaults: input 32, output 64, 22 × 22 volume, hidden
    16), read off its code: ``DynamicEmbedder(feat_channels=32)``, ``FastFlow3DUNet(32, 64)``, ``VolConvBN(22, 22,
    16, 64)``, ``VoteFlowLinearDecoder(64·2 + 32·2, decoder_layers)``; ``HT_CUDA`` and the timer hold none."""
    rows = [("embedder.feature_net.pfn_layers.0.0.weight", (32, 9)), *_bn("embedder.feature_net.pfn_layers.0.1", 32)]
    for step, (c_in, c, n) in enumerate(((32, 64, 4), (64, 128, 6), (128, 256, 6)), start=1):
        for i in range(n):     # ConvWithNorms: conv (bias), batchnorm, GELU
            p = f"backbone.encoder_step_{step}.{i}"
            rows += [(f"{p}.conv.weight", (c, c_in if i == 0 else c, 3, 3)), (f"{p}.conv.bias", (c,)),
                     *_bn(f"{p}.batchnorm", c)]
    for step, (skip, latent) in enumerate(((512, 256), (256, 128), (128, 64)), start=1):   # UpsampleSkip(s, l, l)
        p = f"backbone.decoder_step{step}"
        rows += [(f"{p}.u1_u2.0.weight", (latent, skip, 1, 1)), (f"{p}.u1_u2.0.bias", (latent,)),
                 (f"{p}.u3.weight", (latent, latent, 1, 1)), (f"{p}.u3.bias", (latent,)),
                 (f"{p}.u4_u5.0.weight", (latent, 2 * latent, 3, 3)), (f"{p}.u4_u5.0.bias", (latent,)),
                 (f"{p}.u4_u5.1.weight", (latent, latent, 3, 3)), (f"{p}.u4_u5.1.bias", (latent,))]
    rows += [("backbone.decoder_step4.weight", (64, 64, 3, 3)), ("backbone.decoder_step4.bias", (64,))]
    rows += [("decoder.offset_encoder.weight", (128, 3)), ("decoder.offset_encoder.bias", (128,)),
             ("decoder.decoder.0.weight", (128, 320)), ("decoder.decoder.0.bias", (128,))]
    for i in range(1, decoder_layers):       # Linear(128, 128) + ReLU at 2i, 2i + 1
        rows += [(f"decoder.decoder.{2 * i}.weight", (128, 128)), (f"decoder.decoder.{2 * i}.bias", (128,))]
    last = 2 * decoder_layers
    rows += [(f"decoder.decoder.{last}.weight", (3, 128)), (f"decoder.decoder.{last}.bias", (3,))]
    rows += [("volconv.conv1.conv.weight", (16, 1, 3, 3)), ("volconv.conv1.conv.bias", (16,)),
             *_bn("volconv.conv1.bn", 16),
             ("volconv.conv2.conv.weight", (16, 16, 3, 3)), ("volconv.conv2.conv.bias", (16,)),
             *_bn("volconv.conv2.bn", 16),
             ("volconv.linear.weight", (64, 6 * 6 * 16)), ("volconv.linear.bias", (64,))]
    return rows


def reference_state_dict(decoder_layers=1, seed=0) -> dict[str, torch.Tensor]:
    """The reference checkpoint's ``state_dict`` (prefix ``model.``), random values."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, shape in reference_shapes(decoder_layers):
        if name.endswith("num_batches_tracked"):
            state[f"model.{name}"] = torch.tensor(7)
        elif name.endswith("running_var"):
            state[f"model.{name}"] = 0.5 + torch.rand(shape, generator=g)
        else:
            state[f"model.{name}"] = 0.1 * torch.randn(shape, generator=g)
    return state


def small_model(seed=0, **kw) -> VoteFlow:
    torch.manual_seed(seed)
    return randomize_batchnorm(VoteFlow(VoteFlowConfig(point_cloud_range=SMALL_RANGE, **kw)), seed).eval()


def test_parameter_count_and_config_of_the_reference():
    model = VoteFlow()
    assert n_params(model) == 6_892_755
    assert n_params(VoteFlow(VoteFlowConfig(decoder_layers=4))) == 6_892_755 + 3 * (128 * 128 + 128)
    c = model.config
    assert c.grid_size == (512, 512, 1) and c.num_frames == 2
    # ⌈(2 + 1e-8) / 0.2⌉ = 11 cells each way: a 22 × 22 volume, candidates within 11 cells
    assert c.vote_half_bins == (11, 11) and c.vote_bins == (22, 22)
    assert c.candidate_radius == 11 and c.neighbour_radius == 11
    assert VoteFlowConfig(vote_range_frames=2).vote_bins == (42, 42)
    assert VoteFlowConfig(vote_range_frames=2).neighbour_radius == 11      # the reference's: one frame's range
    with pytest.raises(ValueError, match="two-frame method"):
        VoteFlowConfig(num_frames=3)
    with pytest.raises(ValueError, match="square grid"):
        VoteFlowConfig(point_cloud_range=(-51.2, -25.6, -3, 51.2, 25.6, 3))
    with pytest.raises(ValueError, match="equal x and y voxel sizes"):
        VoteFlowConfig(voxel_size=(0.2, 0.4, 6.0), point_cloud_range=(-51.2, -102.4, -3, 51.2, 102.4, 3))


@pytest.mark.parametrize("layers", [1, 4])
def test_strict_load_of_every_reference_entry(layers):
    state = reference_state_dict(layers)
    model = VoteFlow(VoteFlowConfig(decoder_layers=layers))
    prefix_free = {k[len("model."):]: v for k, v in state.items()}
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == \
        {k: tuple(v.shape) for k, v in prefix_free.items()}
    load_state_strict(model, prefix_free, "voteflow reference")
    for k, v in model.state_dict().items():
        assert torch.equal(v, prefix_free[k]), k


def test_reference_checkpoint_loads_with_no_override(tmp_path):
    from omegaconf import OmegaConf

    state = reference_state_dict(seed=1)
    target = {**REFERENCE_TARGET, "grid_feature_size": [512, 512, 1], "use_bn_in_vol": False}
    cfg = OmegaConf.create({"model": {"name": "voteflow", "target": target}, "voxel_size": [0.2, 0.2, 6],
                            "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3], "num_frames": 2})
    path = tmp_path / "voteflow_best.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": {"cfg": cfg}, "epoch": 11}, path)
    model = deltaflow.load(path, device="cpu")
    assert isinstance(model, VoteFlow) and model.weights.reference_model == "voteflow" and model.weights.epoch == 11
    assert torch.equal(model.volconv.linear.weight, state["model.volconv.linear.weight"])
    quirks = " ".join(model.weights.quirks)
    assert "three-entry form" in quirks and "use_bn_in_vol" in quirks
    c = model.config
    assert (c.src_neighbours, c.dst_candidates, c.decoder_layers, c.use_voting) == (8, 128, 1, True)
    assert published_matches(c) == ["VoteFlow AV2 (voteflow_best.ckpt: 2 frames, 0.2 m pillars, 512×512, m 8, n 128)"]


def test_reference_cfg_translation_rules():
    quirks: list[str] = []
    got = voteflow_from_reference({**REFERENCE_TARGET, "m": 4, "n": 64, "nframes": 2, "decoder_layers": 4,
                                   "use_ball_query": True, "using_voting": False}, {}, quirks)
    assert (got["src_neighbours"], got["dst_candidates"], got["vote_range_frames"], got["decoder_layers"],
            got["use_ball_query"], got["use_voting"]) == (4, 64, 2, 4, True, False)
    assert quirks == []
    VoteFlowConfig.model_validate(got)
    with pytest.raises(ValueError, match="output_channels 32: only 64"):
        voteflow_from_reference({**REFERENCE_TARGET, "output_channels": 32}, {}, [])
    with pytest.raises(ValueError, match="disagrees with range"):
        voteflow_from_reference({**REFERENCE_TARGET, "grid_feature_size": [256, 256]}, {}, [])
    voteflow_from_reference({k: v for k, v in REFERENCE_TARGET.items() if k != "n"}, {}, quirks)
    assert len(quirks) == 1 and "n not in the checkpoint's cfg" in quirks[0]


def pillar_points(*yx):
    """A point at the centre of each (y, x) pillar of the ±6.4 m grid (64 × 64)."""
    return torch.tensor([[x * 0.2 - 6.4 + 0.1, y * 0.2 - 6.4 + 0.1, 0.0] for y, x in yx])


def vox_of(points, batch=None):
    return voxelize(points, batch, PILLARS, SMALL_RANGE, (64, 64, 1))


def test_pillar_table_is_y_major_per_sample():
    # x-major voxeliser order: (x 2, y 9), (x 7, y 3), (x 7, y 4); y-major: (3, 7), (4, 7), (9, 2)
    pts = pillar_points([9, 2], [3, 7], [4, 7], [3, 7], [1, 1])
    batch = torch.tensor([0, 0, 0, 0, 1])
    vox = vox_of(pts, batch)
    table = PillarTable(vox, 2, (64, 64))
    assert table.counts.tolist() == [3, 1]
    assert table.cells[0].tolist() == [[3, 7], [4, 7], [9, 2]]
    assert table.cells[1].tolist() == [[1, 1], [-1, -1], [-1, -1]]
    # each kept point's pillar row (kept points are listed voxel by voxel)
    pillar_of_row = dict(zip(vox.kept_rows.tolist(), zip(table.point_sample.tolist(), table.point_pillar.tolist())))
    assert pillar_of_row == {0: (0, 2), 1: (0, 0), 2: (0, 1), 3: (0, 0), 4: (1, 0)}
    assert PillarTable(vox, 2, (64, 64), rows=5).cells.shape == (2, 5, 2)


def hand_scene():
    """P_t−1 pillars A (5, 5), B (5, 6), C (30, 30); P_t pillars D (2, 2), E (5, 16), A' (6, 7), B' (6, 8): A and B
    move by (+1, +2) cells; columns A = A' = e0, B = B' = e1, D = e0 + e1, E = e1, C = e2."""
    vox0, vox1 = vox_of(pillar_points([5, 5], [5, 6], [30, 30])), vox_of(pillar_points([2, 2], [5, 16], [6, 7], [6, 8]))
    img0, img1 = torch.zeros(1, 32, 64, 64), torch.zeros(1, 32, 64, 64)
    img0[0, 0, 5, 5] = img0[0, 1, 5, 6] = img0[0, 2, 30, 30] = 1.0
    img1[0, 0, 6, 7] = img1[0, 1, 6, 8] = img1[0, 1, 5, 16] = 1.0
    img1[0, :2, 2, 2] = 1.0
    return vox0, vox1, img0, img1


def own_votes():
    """Each P_t−1 pillar's own votes, by hand: bin (Δy + 11, Δx + 11) += cos(column, candidate's column)."""
    own = torch.zeros(3, 22, 22)
    r = 2 ** -0.5
    own[0, 8, 8] += r        # A → D: Δ (−3, −3), cos(e0, e0 + e1)
    own[0, 12, 13] += 1.0    # A → A': Δ (1, 2), cos 1;  A → B' (1, 3): cos 0;  E at Δx 11: d² = 121, outside
    own[1, 8, 7] += r        # B → D: Δ (−3, −4)
    own[1, 11, 21] += 1.0    # B → E: Δ (0, 10), cos(e1, e1); d² = 100 < 121
    own[1, 12, 13] += 1.0    # B → B': Δ (1, 2);  B → A' (1, 1): cos 0
    return own               # C: no P_t pillar within 11 cells


def test_vote_and_local_rigidity_by_hand():
    model = small_model(src_neighbours=2)
    vox0, vox1, img0, img1 = hand_scene()
    with torch.no_grad():
        _, e = model.vote(vox0, vox1, img0, img1)
    # candidates: the first P_t pillars in y-major order (D, E, A', B') within d² < 121
    assert e["knn_idxs_dst"][0].tolist() == [[0, 2, 3] + [-1] * 125, [0, 1, 2, 3] + [-1] * 124, [-1] * 128]
    r = 2 ** -0.5
    assert torch.allclose(e["corr"][0, 0, :4], torch.tensor([r, 1.0, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(e["corr"][0, 1, :4], torch.tensor([r, 1.0, 0.0, 1.0]), atol=1e-6)
    # pooling: A and B each other's nearest; C's nearest after itself is B (d² 1201 < A's 1250)
    assert [sorted(row) for row in e["knn_idxs_src"][0].tolist()] == [[0, 1], [0, 1], [1, 2]]
    own = own_votes()
    vol = e["voting_vol"][0, :, 0]
    assert torch.allclose(vol[0], own[0] + own[1], atol=1e-6) and torch.allclose(vol[1], vol[0])
    assert torch.allclose(vol[2], own[1], atol=1e-6)
    # the translation A and B agree on wins: bin (12, 13) = (Δy, Δx) = (1, 2) cells = (0.2, 0.4) m
    best = int(vol[0].argmax())
    assert (best // 22 - 11, best % 22 - 11) == (1, 2) and vol[0, 12, 13].item() == pytest.approx(2.0)


def test_a_small_cloud_pools_row_zero_again():
    # 3 P_t−1 pillars, 4 neighbours: pytorch3d pads the knn with row 0, so A's votes count twice
    vox0, vox1, img0, img1 = hand_scene()
    with torch.no_grad():
        _, e3 = small_model(src_neighbours=3).vote(vox0, vox1, img0, img1)
        _, e4 = small_model(src_neighbours=4).vote(vox0, vox1, img0, img1)
    assert (e4["knn_idxs_src"][0, :, 3] == 0).all()
    own = own_votes()
    assert torch.allclose(e3["voting_vol"][0, :, 0], (own[0] + own[1])[None].expand(3, -1, -1), atol=1e-6)
    assert torch.allclose(e4["voting_vol"][0, :, 0] - e3["voting_vol"][0, :, 0], own[0][None].expand(3, -1, -1),
                          atol=1e-6)


def test_forward_predicts_every_point_of_p_t_minus_1():
    model = small_model()
    frames, poses, grounds = make_pair(n0=500, n1=700)
    batch = frames_from_numpy(frames, poses, grounds, 2)
    with torch.no_grad():
        out = model(batch)
    assert out.flow_total.shape == (500, 3) and torch.isfinite(out.flow_total).all()
    moved = model.ego_compensation(batch).points[0].numpy()
    inside = ~grounds[0] & (np.abs(moved[:, :2]) < 6.4).all(1) & (np.abs(moved[:, 2]) < 3.0)
    e = out.extras
    assert sorted(e["point_rows"].tolist()) == np.nonzero(inside)[0].tolist()
    assert torch.equal(out.in_range, torch.from_numpy(inside))
    # ground and out-of-range points: ego flow only; the rest a residual
    assert torch.count_nonzero(out.flow_residual[~out.in_range]) == 0
    assert torch.equal(out.flow_total[~out.in_range], out.flow_ego[~out.in_range])
    assert (out.flow_residual[out.in_range].abs().sum(1) > 0).all()
    for key in ("pseudoimages_src", "pseudoimages_dst", "pseudoimages_grid", "feats_voxel_src", "feats_voxel_dst",
                "corr", "voxels_src", "voxels_dst", "knn_idxs_src", "knn_idxs_dst", "voting_vol",
                "points_src_offset", "points_src_voxel_idx"):
        assert key in e, key
    V = int((e["voxels_src"][0, :, 0] >= 0).sum())
    assert out.num_delta_voxels == V and e["voting_vol"].shape == (1, V, 1, 22, 22)
    # the offsets: point − pillar centre, |x|, |y| ≤ 0.1 m
    assert e["points_src_offset"][:, :2].abs().max() <= 0.1 + 1e-6


def test_no_voting_and_ball_query_variants_run():
    frames, poses, grounds = make_pair(n0=300, n1=300)
    batch = frames_from_numpy(frames, poses, grounds, 2)
    with torch.no_grad():
        plain = small_model(use_voting=False)
        assert not hasattr(plain, "volconv") and plain.decoder.decoder[0].in_features == 128 + 128
        assert torch.isfinite(plain(batch).flow_total).all()
        ball = small_model(use_ball_query=True)(batch)
        knn = small_model(knn_ties="cpu")(batch)
    assert ball.extras["knn_idxs_src"].shape == knn.extras["knn_idxs_src"].shape


def test_batch_of_two_is_each_sample_alone():
    model = small_model(seed=1)
    a, b = make_pair(seed=1, n0=300, n1=350), make_pair(seed=2, n0=280, n1=310)
    with torch.no_grad():
        both = model(batch_of([a, b])).flow_total
        alone = torch.cat([model(batch_of([s])).flow_total for s in (a, b)])
    assert torch.allclose(both, alone, atol=1e-5)


def test_training_pads_the_volumes_as_the_reference_and_reaches_every_parameter():
    model = small_model(seed=2).train()
    frames, poses, grounds = make_pair(seed=3, n0=200, n1=600)       # P_t holds more pillars than P_t−1
    out = model(frames_from_numpy(frames, poses, grounds, 2))
    e = out.extras
    src = int((e["voxels_src"][0, :, 0] >= 0).sum())
    dst = int((e["voxels_dst"][0, :, 0] >= 0).sum())
    assert dst > src and e["voting_vol"].shape[1] == dst        # B × max(P_t−1, P_t pillars) volumes, zeros past src
    assert torch.count_nonzero(e["voting_vol"][0, src:]) == 0
    out.flow_total.square().sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.count_nonzero(p.grad) > 0, name


def test_preset_builds_on_the_cpu_and_predicts():
    model = deltaflow.load("voteflow", device="cpu")
    assert isinstance(model, VoteFlow) and model.weights is None
    assert model.config == VoteFlowConfig()
    frames, poses, _ = make_pair(seed=4, n0=400, n1=450)
    flow = model.predict(frames, poses)
    assert flow.shape == (400, 3) and np.isfinite(flow).all()
