"""SeFlow / TeFlow losses on tiny clouds with hand-computed values (deltaflow/losses/{chamfer,seflow,teflow}.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deltaflow.data.batch import FlowPrediction, Frames, SceneFlowBatch
from deltaflow.losses import build_loss
from deltaflow.losses.chamfer import CloudIndex, chamfer, nearest
from deltaflow.losses.config import LossConfig, SelfSupervisedLossConfig
from deltaflow.losses.selfsupervised import SelfSupervisedLoss, split_samples
from deltaflow.losses.seflow import max_motion_cluster_term, static_term
from deltaflow.losses.teflow import consensus_motion

T = torch.tensor


def test_nearest_and_chamfer_by_hand():
    src = T([[0.0, 0, 0], [1.0, 0, 0]])
    tgt = T([[0.0, 0, 0.5]])
    assert nearest(src, tgt).tolist() == [0, 0] and nearest(tgt, src).tolist() == [0]
    # squared: forward (0.25 + 1.25) / 2, backward 0.25
    assert chamfer(src, tgt, cap_m=None).item() == pytest.approx(0.75 + 0.25)
    # cap 1 m: the 1.118 m pair is left out of the forward mean
    assert chamfer(src, tgt, cap_m=1.0).item() == pytest.approx(0.25 + 0.25)
    # distances, not squared
    assert chamfer(src, tgt, cap_m=None, squared=False).item() == pytest.approx((0.5 + math.sqrt(1.25)) / 2 + 0.5)
    # everything beyond the cap, or an empty cloud: 0, still differentiable
    far = chamfer(src, tgt + 10.0, cap_m=2.0)
    assert far.item() == 0.0
    assert chamfer(src[:0], tgt).item() == 0.0


def test_chamfer_gradient_moves_points_onto_the_target():
    src = T([[0.0, 0, 0]], requires_grad=True)
    tgt = T([[1.0, 0, 0]])
    chamfer(src, tgt, cap_m=None).backward()
    # d/dx of (x − 1)² taken twice (both directions) at x = 0: −4
    assert src.grad.tolist() == [[-4.0, 0.0, 0.0]]
    z = T([[1.0, 0, 0]], requires_grad=True)
    chamfer(z, tgt, cap_m=None, squared=False).backward()
    assert torch.isfinite(z.grad).all()          # coincident points: finite gradient


def test_cloud_index_cap_keeps_pairs_at_the_cap_and_drops_farther_ones():
    idx = CloudIndex(T([[0.0, 0, 0], [5.0, 0, 0]]))
    d2, i = idx.query(T([[2.0, 0, 0], [2.0, 0.5, 0], [4.0, 0, 0]]), cap_m=2.0)
    # 2 m exactly is kept (the reference's <=), 2.06 m is not, 1 m finds the second point
    assert d2.tolist() == [4.0, math.inf, 1.0] and i.tolist() == [0, 2, 1]
    # forward 2 → 0 (4); backward 0 → 2 (4), 5 → 2 is 3 m: left out
    assert chamfer(T([[2.0, 0, 0]]), idx, cap_m=2.0).item() == pytest.approx(4.0 + 4.0)
    with pytest.raises(ValueError, match="empty"):
        CloudIndex(T([]).reshape(0, 3)).query(T([[0.0, 0, 0]]))


def test_cloud_index_matches_brute_force_nearest_neighbours_with_and_without_cap():
    rng = np.random.default_rng(3)
    ref = T(rng.uniform(-20, 20, (3000, 3)).astype(np.float32))
    query = T(rng.uniform(-22, 22, (2000, 3)).astype(np.float32))
    full = ((query.double()[:, None, :] - ref.double()[None, :, :]) ** 2).sum(-1)
    best = full.min(dim=1).values.numpy()
    idx = CloudIndex(ref)
    d2, i = idx.query(query)
    # exact squared distances (float64) and a nearest point for every query (ties may pick either)
    assert np.array_equal(d2, best) and np.array_equal(full.numpy()[np.arange(len(query)), i], best)
    d2c, ic = idx.query(query, cap_m=1.0)
    inside = best <= 1.0
    assert 0 < inside.sum() < len(query)
    assert np.array_equal(d2c[inside], best[inside]) and np.isinf(d2c[~inside]).all()
    assert (ic[~inside] == len(ref)).all() and (ic[inside] < len(ref)).all()


def test_static_term_and_max_motion_cluster_term():
    res = T([[3.0, 4, 0], [1.0, 0, 0], [0.0, 0, 0]])
    assert static_term(res, T([False, True, False])).item() == pytest.approx((5.0 + 0.0) / 2)
    assert static_term(res, T([True, True, True])).item() == 0.0
    # a 3-point cluster at x = 0, 1, 2 moved by +2 in x: its P_t points are at 2, 3, 4. From the static
    # positions, the nearest P_t point is x = 2 for all three (distances 2, 1, 0): the farthest point,
    # x = 0, gives the target motion 2
    q = T([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [9.0, 9, 9]])
    tgt = T([[2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    dyn = T([True, True, True])
    r = torch.zeros(4, 3)
    cl = T([1, 1, 1, 0])
    assert max_motion_cluster_term(q, r, cl, tgt, dyn).item() == pytest.approx(2.0)
    r2 = torch.zeros(4, 3)
    r2[:3, 0] = 2.0                               # the right motion: 0
    assert max_motion_cluster_term(q, r2, cl, tgt, dyn).item() == pytest.approx(0.0)
    # the target does not follow the prediction: an overshoot of 3 m costs 3 m, not less
    r3 = torch.zeros(4, 3)
    r3[:3, 0] = 5.0
    assert max_motion_cluster_term(q, r3, cl, tgt, dyn).item() == pytest.approx(3.0)
    # a neighbour labelled static gives no target: the next farthest point with a dynamic neighbour does
    # (x = 0's neighbour is −2 at 2 m, static; x = 1's is 2.5 at 1.5 m, dynamic: target 2.5 − 1 = 1.5)
    tgt2 = T([[-2.0, 0, 0], [2.5, 0, 0]])
    assert max_motion_cluster_term(q, r, cl, tgt2, T([False, True])).item() == pytest.approx(1.5)
    assert max_motion_cluster_term(q, r, cl, tgt, T([False, False, False])).item() == 0.0
    assert max_motion_cluster_term(q, r, torch.zeros(4, dtype=torch.int64), tgt, dyn).item() == 0.0


def _batch(frames_pts, poses, dynamic, cluster, timestamps, ground=None):
    """One sample; frames oldest → newest, P_{t−1} = frames[-2]."""
    pts = [T(p, dtype=torch.float32).reshape(-1, 3) for p in frames_pts]
    offsets = [T([0, len(p)]) for p in pts]
    frames = Frames(points=pts, offsets=offsets, poses=T(np.stack(poses)[None], dtype=torch.float64),
                    ground_mask=ground or [torch.zeros(len(p), dtype=torch.bool) for p in pts],
                    dynamic=[T(d, dtype=torch.bool) for d in dynamic], cluster=[T(c, dtype=torch.int64) for c in cluster])
    return SceneFlowBatch(frames=frames, labels=None, log_ids=["x"], timestamps=T([timestamps]), frame_interval_s=0.1)


def _pred(batch, residual):
    f = batch.frames
    p = f.points[-2].double()
    Tm = torch.linalg.inv(f.poses[0, -1]) @ f.poses[0, -2]
    ego = (p @ Tm[:3, :3].T + Tm[:3, 3] - p).float()
    residual = T(residual, dtype=torch.float32).reshape(-1, 3).requires_grad_(True)
    return FlowPrediction(flow_total=ego + residual, flow_ego=ego, flow_residual=residual, offsets=f.offsets[-2],
                          in_range=torch.ones(len(p), dtype=torch.bool), num_delta_voxels=0)


def _pose(x):
    P = np.eye(4)
    P[0, 3] = x
    return P


def test_split_samples_moves_frames_into_the_latest_ego_frame_and_drops_clamped_history():
    # the ego drives +1 m per frame; a static point at world x = 5 is seen at 5 − x_ego in each frame
    hist, prev, cur = [[3.0, 0, 0]], [[4.0, 0, 0]], [[3.0, 0, 0]]
    b = _batch([hist, hist, prev, cur], [_pose(2), _pose(2), _pose(1), _pose(2)],
               [[0], [0], [0], [0]], [[0], [0], [0], [0]], [8, 8, 9, 10])
    s = split_samples(_pred(b, [[0.0, 0, 0]]), b)[0]
    assert s.source.tolist() == [[3.0, 0.0, 0.0]] and s.next.points.tolist() == [[3.0, 0.0, 0.0]]
    assert s.next.offset == 1.0
    assert len(s.history) == 1 and s.history[0].offset == -1.0        # the repeated frame 8 counts once
    assert s.history[0].points.tolist() == [[3.0, 0.0, 0.0]]
    seflow_view = split_samples(_pred(b, [[0.0, 0, 0]]), b, history=False)[0]   # SeFlow's: P_t only
    assert seflow_view.history == [] and seflow_view.next.points.tolist() == [[3.0, 0.0, 0.0]]


def test_seflow_loss_is_zero_for_the_true_motion_and_hand_valued_for_zero_flow():
    # two static points and a dynamic 1-point "cluster"... of 2 points moving +0.5 m in x
    prev = [[0.0, 0, 0], [0.0, 5, 0], [10.0, 0, 0], [10.0, 0.2, 0]]
    cur = [[0.0, 0, 0], [0.0, 5, 0], [10.5, 0, 0], [10.5, 0.2, 0]]
    dyn = [[0, 0, 1, 1], [0, 0, 1, 1]]
    cl = [[0, 0, 1, 1], [0, 0, 1, 1]]
    b = _batch([prev, cur], [np.eye(4), np.eye(4)], dyn, cl, [0, 1])
    few = {"min_dynamic_points": 0}                     # the reference needs > 256 dynamic points
    loss = build_loss({"name": "seflow", "self_supervised": few})
    assert isinstance(loss, SelfSupervisedLoss)
    good = loss(_pred(b, [[0, 0, 0], [0, 0, 0], [0.5, 0, 0], [0.5, 0, 0]]), b)
    assert good.total.item() == pytest.approx(0.0, abs=1e-10) and set(good.terms) == {
        "chamfer", "dynamic_chamfer", "static", "cluster"}
    zero = loss(_pred(b, np.zeros((4, 3))), b)
    t = {k: v.item() for k, v in zero.terms.items()}
    # chamfer: forward mean of squared NN distances (0, 0, 0.25, 0.25) / 4, backward the same
    assert t["chamfer"] == pytest.approx(0.125 + 0.125)
    assert t["dynamic_chamfer"] == pytest.approx(0.25 + 0.25)
    assert t["static"] == 0.0
    assert t["cluster"] == pytest.approx(0.5)             # NN motion 0.5 for both points
    # weights scale the terms
    w = build_loss({"name": "seflow", "self_supervised": {"chamfer_weight": 2.0, "cluster_weight": 0.0, **few}})
    t2 = w(_pred(b, np.zeros((4, 3))), b).terms
    assert t2["chamfer"].item() == pytest.approx(0.5) and t2["cluster"].item() == 0.0
    # with the reference's threshold, 2 dynamic points are too few for the dynamic terms
    t3 = build_loss({"name": "seflow"})(_pred(b, np.zeros((4, 3))), b).terms
    assert t3["dynamic_chamfer"].item() == 0.0 and t3["cluster"].item() == 0.0 and t3["chamfer"].item() > 0


def test_teflow_multi_frame_chamfer_uses_history_at_constant_velocity():
    # one dynamic point moving +0.5 m per frame, seen in 3 frames
    b = _batch([[[-0.5, 0, 0]], [[0.0, 0, 0]], [[0.5, 0, 0]]], [np.eye(4)] * 3,
               [[1], [1], [1]], [[0], [0], [0]], [0, 1, 2])
    loss = build_loss({"name": "teflow", "self_supervised": {"min_dynamic_points": 0}})
    good = loss(_pred(b, [[0.5, 0, 0]]), b)
    assert good.terms["chamfer"].item() == pytest.approx(0.0) and good.terms["dynamic_chamfer"].item() == 0.0
    zero = loss(_pred(b, [[0.0, 0, 0]]), b).terms
    # P_t (weight 1): 0.25 + 0.25; P_{t−2} at −0.5 (weight ½): 0.25 + 0.25; mean over the 2 frames
    assert zero["chamfer"].item() == pytest.approx((0.5 + 0.5 * 0.5) / 2)
    assert zero["dynamic_chamfer"].item() == pytest.approx((0.5 + 0.5 * 0.5) / 2)
    assert zero["static"].item() == 0.0 and zero["temporal_cluster"].item() == 0.0   # no cluster
    # the cap grows with the offset (1 m → √2 m at k = −2): a static point predicted to move 0.6 m/frame is
    # 0.6 m off in P_t and P_{t−2} (weights 1, ½) and 1.2 m off in P_{t−3} (weight ¼), still within its cap
    b2 = _batch([[[0.0, 0, 0]]] * 4, [np.eye(4)] * 4, [[0]] * 4, [[0]] * 4, [0, 1, 2, 3])
    capped = build_loss({"name": "teflow", "self_supervised": {"chamfer_cap_m": 1.0}})(_pred(b2, [[0.6, 0, 0]]), b2)
    assert capped.terms["chamfer"].item() == pytest.approx((0.72 + 0.5 * 0.72 + 0.25 * 2.88) / 3)
    assert capped.terms["static"].item() == pytest.approx(0.6)


def test_seflowpp_checks_the_motion_forwards_and_backwards():
    # one dynamic point moving +0.5 m per frame, seen in P_t−2, P_t−1, P_t
    b = _batch([[[-0.5, 0, 0]], [[0.0, 0, 0]], [[0.5, 0, 0]]], [np.eye(4)] * 3,
               [[1], [1], [1]], [[0], [0], [0]], [0, 1, 2])
    loss = build_loss({"name": "seflowpp", "self_supervised": {"min_dynamic_points": 0}})
    good = loss(_pred(b, [[0.5, 0, 0]]), b)
    assert good.total.item() == pytest.approx(0.0, abs=1e-12)
    zero = loss(_pred(b, [[0.0, 0, 0]]), b).terms
    # forward: 0.25 + 0.25 (both ways) to P_t; backward: the same to P_t−2; halved sum
    assert zero["chamfer"].item() == pytest.approx((0.5 + 0.5) / 2)
    assert zero["dynamic_chamfer"].item() == pytest.approx((0.5 + 0.5) / 2)
    assert zero["static"].item() == 0.0 and zero["cluster"].item() == 0.0
    # a prediction of +1.0: forward 0.25 off, backward (q − 1.0 vs −0.5) 0.25 off as well
    over = loss(_pred(b, [[1.0, 0, 0]]), b).terms
    assert over["chamfer"].item() == pytest.approx((0.5 + 0.5) / 2)
    # a motion right backwards (P_t−2 at −0.5) but wrong forwards (P_t at +1.0) costs the forward half only
    b2 = _batch([[[-0.5, 0, 0]], [[0.0, 0, 0]], [[1.0, 0, 0]]], [np.eye(4)] * 3,
                [[1], [1], [1]], [[0], [0], [0]], [0, 1, 2])
    half = loss(_pred(b2, [[0.5, 0, 0]]), b2).terms
    assert half["chamfer"].item() == pytest.approx((0.5 + 0.0) / 2)
    # at the start of a log (P_t−2 a clamped repeat of P_t−1) only the forward terms count, whole
    b3 = _batch([[[0.0, 0, 0]], [[0.0, 0, 0]], [[0.5, 0, 0]]], [np.eye(4)] * 3,
                [[1], [1], [1]], [[0], [0], [0]], [1, 1, 2])
    start = loss(_pred(b3, [[0.0, 0, 0]]), b3).terms
    assert start["chamfer"].item() == pytest.approx(0.5)
    # the reference's dynamic-point threshold leaves the dynamic terms out for one point
    assert build_loss({"name": "seflowpp"})(_pred(b, [[0.0, 0, 0]]), b).terms["dynamic_chamfer"].item() == 0.0


def test_teflow_consensus_motion_votes_by_cosine_with_distance_and_time_weights():
    cfg = SelfSupervisedLossConfig()
    cands = np.array([[1.0, 0, 0], [1.0, 0.1, 0], [0.0, 1, 0], [0.9, 0, 0]])   # last: the network's
    dists = np.array([1.0, 1.0, 4.0, 0.9])
    # d̂ = (d − 0.9) / 3.1: weights 1.0323, 1.0323, 2.0, 1.0; the x group (0, 1, 3) scores 3.06 > 2.0
    w = 1 + (dists - 0.9) / (3.1 + 1e-6)
    expect = (w[[0, 1, 3], None] * cands[[0, 1, 3]]).sum(0) / w[[0, 1, 3]].sum()
    out = consensus_motion(cands, dists, np.ones(4), cfg)
    assert np.allclose(out, expect) and np.allclose(out, [0.967369, 0.033684, 0.0], atol=1e-6)
    # a heavier time weight makes the lone y candidate win: its own motion, exactly
    assert np.allclose(consensus_motion(cands, dists, np.array([1.0, 1.0, 5.0, 1.0]), cfg), [0.0, 1.0, 0.0])
    # nothing moves: the target is zero motion
    assert np.allclose(consensus_motion(np.zeros((3, 3)), np.zeros(3), np.ones(3), cfg), 0.0)


def test_teflow_temporal_cluster_term_outvotes_an_aliased_frame():
    # 12 points 1 m apart along x moving +0.3 m per frame, frames at offsets −2, −1, 0 (P_{t−1}), +1.
    # P_t and P_{t−2}… P_{t−2} (k = −1) give the true +0.3 from every point; P_{t−3} (k = −2) is aliased:
    # a point's nearest neighbour there is the next point's copy, 0.4 m ahead → −0.2 m/frame, except the
    # leading point's. The +0.3 group outvotes the aliased one and is the target.
    c = np.stack([np.arange(10.0, 22.0), np.zeros(12), np.zeros(12)], axis=1)
    v = np.array([0.3, 0.0, 0.0])
    static = np.array([[0.0, -5, 0], [1.0, -5, 0]])
    fr = [np.concatenate([c + k * v, static]) for k in (-2, -1, 0, 1)]
    dyn = [[1] * 12 + [0, 0]] * 4
    cl = [[1] * 12 + [0, 0]] * 4
    b = _batch(fr, [np.eye(4)] * 4, dyn, cl, [0, 1, 2, 3])
    loss = build_loss({"name": "teflow"})
    true_res = np.concatenate([np.tile(v, (12, 1)), np.zeros((2, 3))])
    assert loss(_pred(b, true_res), b).terms["temporal_cluster"].item() == pytest.approx(0.0, abs=1e-6)
    out = loss(_pred(b, np.zeros((14, 3))), b)
    # point level: mean over 12 points × 3 axes of (0 − 0.3)² on x = 0.03; cluster level: 0.3
    assert out.terms["temporal_cluster"].item() == pytest.approx(0.03 + 0.3, abs=1e-6)
    out.total.backward()


def test_self_supervised_loss_refuses_batches_without_labels_and_supervised_names():
    b = _batch([[[0.0, 0, 0]], [[0.0, 0, 0]]], [np.eye(4)] * 2, [[0], [0]], [[0], [0]], [0, 1])
    b.frames.dynamic = None
    with pytest.raises(ValueError, match="deltaflow label"):
        build_loss({"name": "seflow"})(_pred(b, [[0.0, 0, 0]]), b)
    with pytest.raises(ValueError, match="seflow, seflowpp or teflow"):
        SelfSupervisedLoss(LossConfig(name="deltaflow"))
