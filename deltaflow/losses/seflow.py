"""SeFlow's self-supervised loss (ECCV 2024; SPEC §8), four terms on one sample (each weighted):

* ``chamfer``: truncated Chamfer between the moved points q + ΔF and P_t, both ways (pairs within
  the cap, squared distances);
* ``dynamic_chamfer``: the same between the dynamic points of both frames only (no cap by default);
* ``static``: mean ‖ΔF‖ over the points labelled static (their residual flow should vanish);
* ``cluster``: every point of a dynamic cluster should move like the cluster's point whose
  nearest-neighbour motion is largest: for q + ΔF matched to its nearest P_t point n(q), the
  candidate motion is n(q) − q; the cluster's target is the candidate of largest norm, and the term
  is the mean ‖ΔF_p − target‖ over all clustered points. (Nearest-neighbour motion underestimates a
  moving object's motion almost everywhere on it, hence the maximum.)
"""
from __future__ import annotations

import torch

from deltaflow.losses.chamfer import chamfer, nearest
from deltaflow.losses.config import SelfSupervisedLossConfig


def static_term(residual: torch.Tensor, dynamic: torch.Tensor) -> torch.Tensor:
    static = ~dynamic
    if not bool(static.any()):
        return residual.sum() * 0.0
    return torch.linalg.vector_norm(residual[static], dim=-1).mean()


def max_motion_cluster_term(source: torch.Tensor, residual: torch.Tensor, cluster: torch.Tensor,
                            target: torch.Tensor) -> torch.Tensor:
    """Mean over clustered points of ‖ΔF_p − m_c‖, m_c the largest NN motion n(q + ΔF) − q of cluster c."""
    clustered = cluster > 0
    if not bool(clustered.any()) or len(target) == 0:
        return residual.sum() * 0.0
    q, r, c = source[clustered], residual[clustered], cluster[clustered]
    motion = target[nearest(q + r.detach(), target)] - q
    norm = torch.linalg.vector_norm(motion, dim=-1)
    cluster_target = torch.empty_like(motion)
    for cid in torch.unique(c):
        m = c == cid
        cluster_target[m] = motion[m][torch.argmax(norm[m])]
    cluster_target = cluster_target.detach()
    return torch.linalg.vector_norm(r - cluster_target, dim=-1).mean()


def seflow_terms(s, cfg: SelfSupervisedLossConfig) -> dict[str, torch.Tensor]:
    moved = s.source + s.residual
    nxt = s.next
    return {
        "chamfer": cfg.chamfer_weight * chamfer(moved, nxt.points, cfg.chamfer_cap_m, cfg.chamfer_squared),
        "dynamic_chamfer": cfg.dynamic_chamfer_weight * chamfer(
            moved[s.dynamic], nxt.points[nxt.dynamic], cfg.dynamic_chamfer_cap_m, cfg.chamfer_squared),
        "static": cfg.static_weight * static_term(s.residual, s.dynamic),
        "cluster": cfg.cluster_weight * max_motion_cluster_term(s.source, s.residual, s.cluster, nxt.points),
    }
