"""TeFlow's self-supervised loss (CVPR 2026; SPEC §8) for the unchanged multi-frame ΔFlow, on one sample:

* ``chamfer`` (multi-frame): the truncated Chamfer of q + ΔF against P_t, plus
  ``history_chamfer_weight`` × the mean over the distinct history frames P_{t−1+k} (k = −1, −2, …) of
  the Chamfer of q + k·ΔF against that frame (constant velocity over the window);
* ``static``: mean ‖ΔF‖ over the points labelled static;
* ``temporal_cluster``: each dynamic cluster of P_{t−1} follows the motion that the whole window
  agrees on. Motion candidates (velocities in m/frame) are displacements from a subsample of the
  cluster's points to the nearby dynamic points of every other frame of the window, divided by that
  frame's time offset, plus zero motion and the SeFlow candidate (the largest nearest-neighbour
  motion towards P_t). Each candidate v is scored RANSAC-style by its inliers: the cluster points
  that, moved by k·v, land within ``ransac_inlier_m`` of a dynamic point of frame k, summed over all
  frames; the ``top_k`` best candidates are averaged weighted by their inlier counts, and the term is
  the mean ‖ΔF_p − target‖ over the clustered points. A motion consistent over several frames wins over
  the nearest-neighbour shortcuts that a single pair allows.

The candidate generation and scoring above are our reading of "RANSAC-weighted top-k motion
candidates over frames" (SPEC §8); the defaults of their settings are ours (losses/config.py).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from deltaflow.losses.chamfer import chamfer, nearest
from deltaflow.losses.config import SelfSupervisedLossConfig
from deltaflow.losses.seflow import static_term

_CANDIDATE_RADIUS_M = 3.0   # per frame of offset: no road user moves 30 m/s between frames here
_NEIGHBOURS = 8             # dynamic neighbours per subsampled point and frame


def multi_frame_chamfer(s, cfg: SelfSupervisedLossConfig) -> torch.Tensor:
    fwd = chamfer(s.source + s.residual, s.next.points, cfg.chamfer_cap_m, cfg.chamfer_squared)
    if not s.history or cfg.history_chamfer_weight == 0:
        return fwd
    back = torch.stack([chamfer(s.source + h.offset * s.residual, h.points, cfg.chamfer_cap_m, cfg.chamfer_squared)
                        for h in s.history]).mean()
    return fwd + cfg.history_chamfer_weight * back


def consensus_motion(points: np.ndarray, frames: list[tuple[np.ndarray, float]], seed_candidates: np.ndarray,
                     cfg: SelfSupervisedLossConfig, rng: np.random.Generator) -> np.ndarray:
    """The RANSAC-weighted top-k velocity (3,) of one cluster (``points`` (P, 3), float64) given the
    dynamic points of the other frames with their time offsets."""
    sample = points if len(points) <= 64 else points[rng.choice(len(points), 64, replace=False)]
    trees = [(cKDTree(ref), ref, k) for ref, k in frames if len(ref)]
    cands = [np.zeros((1, 3)), seed_candidates.reshape(-1, 3)]
    per_frame = max(1, cfg.max_candidates // max(1, len(trees)))
    for tree, ref, k in trees:
        src = sample if len(sample) * _NEIGHBOURS <= per_frame else \
            sample[rng.choice(len(sample), max(1, per_frame // _NEIGHBOURS), replace=False)]
        d, idx = tree.query(src, k=min(_NEIGHBOURS, len(ref)), distance_upper_bound=_CANDIDATE_RADIUS_M * abs(k))
        idx = np.asarray(idx).reshape(len(src), -1)
        ok = np.isfinite(np.asarray(d).reshape(len(src), -1))
        rows = np.repeat(np.arange(len(src)), idx.shape[1]).reshape(idx.shape)
        cands.append((ref[idx[ok]] - src[rows[ok]]) / k)
    cands = np.concatenate(cands)
    if not trees:
        return np.zeros(3)
    score = np.zeros(len(cands))
    for tree, _, k in trees:
        moved = (sample[None, :, :] + k * cands[:, None, :]).reshape(-1, 3)
        d, _ = tree.query(moved, k=1, distance_upper_bound=cfg.ransac_inlier_m)
        score += np.isfinite(d).reshape(len(cands), len(sample)).sum(axis=1)
    top = np.argsort(-score, kind="stable")[:cfg.top_k]
    w = score[top]
    if w.sum() <= 0:
        return np.zeros(3)
    return (cands[top] * w[:, None]).sum(axis=0) / w.sum()


def temporal_cluster_term(s, cfg: SelfSupervisedLossConfig, seed: int = 0) -> torch.Tensor:
    clustered = s.cluster > 0
    if not bool(clustered.any()):
        return s.residual.sum() * 0.0
    frames = [(f.points[f.dynamic].detach().cpu().numpy().astype(np.float64), f.offset)
              for f in [s.next, *s.history] if f.offset != 0]
    q_all = s.source[clustered]
    r_all = s.residual[clustered]
    c_all = s.cluster[clustered]
    # SeFlow's candidate: the largest nearest-neighbour motion towards P_t of each cluster
    nn_motion = (s.next.points[nearest(q_all + r_all.detach(), s.next.points)] - q_all) if len(s.next.points) \
        else torch.zeros_like(q_all)
    q_np = q_all.detach().cpu().numpy().astype(np.float64)
    nn_np = nn_motion.detach().cpu().numpy().astype(np.float64)
    c_np = c_all.cpu().numpy()
    rng = np.random.default_rng(seed)
    target = np.zeros_like(q_np)
    for cid in np.unique(c_np):
        m = c_np == cid
        seed_cand = nn_np[m][np.argmax(np.linalg.norm(nn_np[m], axis=1))]
        target[m] = consensus_motion(q_np[m], frames, seed_cand, cfg, rng)
    target_t = torch.from_numpy(target).to(r_all.dtype).to(r_all.device)
    return torch.linalg.vector_norm(r_all - target_t, dim=-1).mean()


def teflow_terms(s, cfg: SelfSupervisedLossConfig) -> dict[str, torch.Tensor]:
    return {
        "chamfer": cfg.chamfer_weight * multi_frame_chamfer(s, cfg),
        "static": cfg.static_weight * static_term(s.residual, s.dynamic),
        "temporal_cluster": cfg.temporal_cluster_weight * temporal_cluster_term(s, cfg),
    }
