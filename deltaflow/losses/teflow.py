"""TeFlow's self-supervised loss (CVPR 2026; SPEC §8) on the ΔFlow backbone, on one sample.

The window's other frames — P_t (offset k = +1 from P_{t−1}) and the distinct history frames
P_{t−2}, P_{t−3}, … (k = −1, −2, …) — all supervise the residual ΔF of P_{t−1} under constant
velocity: q + k·ΔF should land on frame k. The terms follow the TeFlow reference's loss:

* ``chamfer``: Σ_k w_k · Chamfer(q + k·ΔF, frame k) / (number of frames), w = 1 for P_t and
  ``history_chamfer_decay``^|k| (½^|k|) for history frames; the cap grows with the time offset
  (``chamfer_cap_m``·√|k|: the reference's squared cap 4·|k|);
* ``dynamic_chamfer``: the same between the dynamic points only, for the frames where both clouds
  have more than ``min_dynamic_points`` dynamic points;
* ``static``: mean ‖ΔF‖ over the points labelled static;
* ``temporal_cluster``: each dynamic cluster of P_{t−1} follows the motion its window agrees on.
  Candidates (velocities in m/frame): for every frame, the ``top_k`` cluster points farthest from
  their nearest point of that frame (searched from the static positions q) give (n − q)/|k|, signed
  by the direction of time, with time weight ``time_decay``^|k|; plus the network's own mean ΔF of
  the cluster (weight ``network_estimate_weight``). Candidate distances (squared NN distances; the
  network's: its norm) are min-max normalised to d̂, a candidate's weight is its time weight · (1 + d̂).
  Candidates vote by cosine similarity (> ``ransac_cos_threshold``); the one with the largest
  weighted inlier sum wins and the target is the weighted mean of its inliers. The term is the mean
  squared error of the cluster points' ΔF against their target (over all points and axes) plus the
  mean over clusters of the mean ‖ΔF − target‖.

Two deviations from the reference: the target is a pseudo-label, no gradient flows through it (the
reference keeps the network candidate's gradient in it); and, as in SeFlow's cluster term here
(seflow.py), a point whose nearest neighbour in frame k is beyond that frame's Chamfer cap gives no
candidate — it has no counterpart there, and ranked among the farthest it would propose absurd motions.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from deltaflow.losses.chamfer import chamfer
from deltaflow.losses.config import SelfSupervisedLossConfig
from deltaflow.losses.seflow import has_dynamic, static_term


def _frame_weight(frame, is_next: bool, cfg: SelfSupervisedLossConfig) -> float:
    return 1.0 if is_next else cfg.history_chamfer_decay ** abs(frame.offset)


def _cap(cfg: SelfSupervisedLossConfig, offset: float) -> float | None:
    return None if cfg.chamfer_cap_m is None else cfg.chamfer_cap_m * math.sqrt(abs(offset))


def multi_frame_chamfer(s, cfg: SelfSupervisedLossConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(chamfer, dynamic chamfer), each the weighted sum over the window's frames / their number."""
    frames = [s.next, *s.history]
    total = dynamic_total = s.residual.sum() * 0.0
    for i, f in enumerate(frames):
        w = _frame_weight(f, i == 0, cfg)
        moved = s.source + f.offset * s.residual
        if cfg.chamfer_weight > 0:
            total = total + w * chamfer(moved, f.index, _cap(cfg, f.offset), cfg.chamfer_squared)
        if cfg.dynamic_chamfer_weight > 0 and has_dynamic(s.dynamic, f.dynamic, cfg.min_dynamic_points):
            dynamic_total = dynamic_total + w * chamfer(moved[s.dynamic], f.dynamic_index, _cap(cfg, f.offset),
                                                        cfg.chamfer_squared)
    return total / len(frames), dynamic_total / len(frames)


def _cosine(a: np.ndarray) -> np.ndarray:
    """Pairwise cosine similarity of the rows of ``a``; 0 for a zero row (as torch's, eps 1e-8)."""
    n = np.maximum(np.linalg.norm(a, axis=1), 1e-8)
    return (a @ a.T) / (n[:, None] * n[None, :])


def consensus_motion(candidates: np.ndarray, distances: np.ndarray, weights: np.ndarray,
                     cfg: SelfSupervisedLossConfig) -> np.ndarray:
    """The voted motion (3,) of one cluster from its candidates (C, 3): the last row is the network's
    estimate (its weight ``weights[-1]``, its distance its norm), the others come from the frames."""
    d_hat = (distances - distances.min()) / (distances.max() - distances.min() + 1e-6)
    w = weights * (1.0 + d_hat)
    inlier = _cosine(candidates) > cfg.ransac_cos_threshold
    best = int(np.argmax(inlier.astype(np.float64) @ w))
    sel = inlier[best]
    denom = w[sel].sum()
    return (w[sel, None] * candidates[sel]).sum(axis=0) / denom if denom > 1e-6 else candidates[best]


def cluster_targets(s, cfg: SelfSupervisedLossConfig) -> tuple[np.ndarray, list[np.ndarray]]:
    """The voted motion of every dynamic cluster of P_{t−1}: (K, 3) float64 over the clustered points
    (``s.cluster > 0``, in their order; NaN where a cluster got no candidate) and the member rows of
    each cluster that has a target."""
    clustered = s.cluster > 0
    q = s.source[clustered]
    c = s.cluster[clustered].cpu().numpy()
    goal = np.full((len(c), 3), np.nan)
    frames = [f for f in [s.next, *s.history] if len(f.points)]
    if not len(c) or not frames:
        return goal, []
    q_np = q.detach().cpu().numpy().astype(np.float64)
    r_np = s.residual[clustered].detach().cpu().numpy().astype(np.float64)
    searched = []
    for f in frames:
        d2, idx = f.index.query(q)
        cap = _cap(cfg, f.offset)
        reach = np.ones(len(d2), dtype=bool) if cap is None else d2 <= cap * cap
        searched.append((f, d2, idx, reach, f.points.detach().cpu().numpy().astype(np.float64)))
    targeted = []
    for cid in np.unique(c):
        members = np.flatnonzero(c == cid)
        if len(members) <= cfg.top_k:
            continue
        cands, dists, tws = [], [], []
        for f, d2, idx, reach, pts in searched:
            # the farthest points that still have a counterpart within the cap (see the module docstring)
            near = members[reach[members]]
            top = near[np.argsort(-d2[near], kind="stable")[:cfg.top_k]]
            if not len(top):
                continue
            k = abs(f.offset)
            cands.append((pts[idx[top]] - q_np[top]) / k * (1.0 if f.offset > 0 else -1.0))
            dists.append(d2[top])
            tws.append(np.full(len(top), cfg.time_decay ** k))
        if not cands:
            continue
        net = r_np[members].mean(axis=0)
        goal[members] = consensus_motion(np.concatenate([*cands, net[None]]),
                                         np.concatenate([*dists, [np.linalg.norm(net)]]),
                                         np.concatenate([*tws, [cfg.network_estimate_weight]]), cfg)
        targeted.append(members)
    return goal, targeted


def temporal_cluster_term(s, cfg: SelfSupervisedLossConfig) -> torch.Tensor:
    goal, targeted = cluster_targets(s, cfg)
    if not targeted:
        return s.residual.sum() * 0.0
    r = s.residual[s.cluster > 0]
    used = torch.from_numpy(np.isfinite(goal[:, 0])).to(r.device)
    goal_t = torch.from_numpy(np.nan_to_num(goal)).to(r.dtype).to(r.device)
    point_level = torch.nn.functional.mse_loss(r[used], goal_t[used])
    cluster_level = torch.stack([torch.linalg.vector_norm(r[m] - goal_t[m], dim=-1).mean()
                                 for m in (torch.from_numpy(x).to(r.device) for x in targeted)]).mean()
    return point_level + cluster_level


def teflow_terms(s, cfg: SelfSupervisedLossConfig) -> dict[str, torch.Tensor]:
    ch, dyn = multi_frame_chamfer(s, cfg)
    return {
        "chamfer": cfg.chamfer_weight * ch,
        "dynamic_chamfer": cfg.dynamic_chamfer_weight * dyn,
        "static": cfg.static_weight * static_term(s.residual, s.dynamic),
        "temporal_cluster": cfg.cluster_weight * (temporal_cluster_term(s, cfg) if cfg.cluster_weight > 0
                                                  else s.residual.sum() * 0.0),
    }
