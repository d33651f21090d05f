"""SeFlow's self-supervised loss (ECCV 2024; SPEC §8), four terms on one sample (each weighted).

Everything is in the ego frame of P_t: q is a point of P_{t−1} at its static position, ΔF the
network's residual flow. The terms follow the SeFlow reference's loss:

* ``chamfer``: truncated Chamfer between the moved points q + ΔF and P_t, both ways (squared
  distances, pairs within ``chamfer_cap_m`` = 2 m, the reference's squared cap 4), the sum of the two
  directions' means as in OpenSceneFlow's ``seflowLoss``. (SeFlow's first release halved both Chamfer
  terms, which is ``chamfer_weight`` = ``dynamic_chamfer_weight`` = 0.5 here; up to the loss scale that
  balance is static and cluster weight 2 — on the CPU benchmark it did worse, see the CPU preset);
* ``dynamic_chamfer``: the same between the dynamic points of both frames, with the same cap; only
  when both frames have more than ``min_dynamic_points`` (256) dynamic points, else 0;
* ``static``: mean ‖ΔF‖ over the points labelled static (their residual flow should vanish);
* ``cluster`` (under the same dynamic-point condition): every point of a dynamic cluster should move
  like the cluster's most displaced point. Each cluster point's nearest P_t point is found from its
  *static* position q (no predicted flow, so the target does not chase the prediction); the cluster's
  points are ranked by that distance, the first whose neighbour is labelled dynamic gives the target
  motion n − q, and the term is the mean ‖ΔF_p − target‖ over the points of all clusters that have
  one. (Nearest-neighbour motion underestimates a moving object's motion almost everywhere on it,
  hence the largest.) The reference falls back to a constant (no gradient) when no cluster has a
  target; here that is 0.

  One deviation: a point whose neighbour is farther than the Chamfer cap (2 m per frame, 72 km/h —
  the largest motion the reference's own truncation assumes) gives no target here, where the
  reference ranks it too. Such a point has no counterpart in P_t (occluded, or its object left the
  range), and ranked first it makes the target absurd: on 30 simulated samples (AV2 rig) the
  reference's rule gave cars a 90th-percentile target of 20.5 m/frame for a true 0.87; with the cap
  1.4 m, and the median error fell from 0.22 to 0.18 m.
"""
from __future__ import annotations

import numpy as np
import torch

from deltaflow.losses.chamfer import CloudIndex, chamfer
from deltaflow.losses.config import SelfSupervisedLossConfig


def static_term(residual: torch.Tensor, dynamic: torch.Tensor) -> torch.Tensor:
    static = ~dynamic
    if not bool(static.any()):
        return residual.sum() * 0.0
    return torch.linalg.vector_norm(residual[static], dim=-1).mean()


def has_dynamic(source_dynamic: torch.Tensor, target_dynamic: torch.Tensor, min_points: int) -> bool:
    """The reference's condition for the dynamic terms: both clouds have more than ``min_points``
    dynamic points (fewer are mostly label noise)."""
    return int(source_dynamic.sum()) > min_points and int(target_dynamic.sum()) > min_points


def max_motion_cluster_term(source: torch.Tensor, residual: torch.Tensor, cluster: torch.Tensor,
                            target: torch.Tensor | CloudIndex, target_dynamic: torch.Tensor,
                            cap_m: float | None = None) -> torch.Tensor:
    """Mean over the points of the clusters with a target of ‖ΔF_p − m_c‖: m_c = n(q*) − q*, q* the point
    of cluster c farthest from its nearest ``target`` point n(q*) among those whose n is dynamic and
    (with ``cap_m``) not farther than ``cap_m``."""
    clustered = cluster > 0
    index = target if isinstance(target, CloudIndex) else CloudIndex(target)
    if not bool(clustered.any()) or len(index) == 0:
        return residual.sum() * 0.0
    q, r = source[clustered], residual[clustered]
    c = cluster[clustered].cpu().numpy()
    d2, idx = index.query(q)
    nn_dynamic = target_dynamic.cpu().numpy()[idx]
    goal = torch.zeros_like(q)
    used = np.zeros(len(q), dtype=bool)
    for cid in np.unique(c):
        members = np.flatnonzero(c == cid)
        ranked = members[np.argsort(-d2[members], kind="stable")]
        ranked = ranked[nn_dynamic[ranked] & (d2[ranked] <= (np.inf if cap_m is None else cap_m ** 2))]
        if len(ranked) == 0:
            continue                       # no point of the cluster sees a dynamic neighbour within the cap
        best = int(ranked[0])
        goal[members] = index.points[int(idx[best])] - q[best]
        used[members] = True
    if not used.any():
        return residual.sum() * 0.0
    keep = torch.from_numpy(used).to(r.device)
    return torch.linalg.vector_norm(r[keep] - goal[keep].detach(), dim=-1).mean()


def seflow_terms(s, cfg: SelfSupervisedLossConfig) -> dict[str, torch.Tensor]:
    moved = s.source + s.residual
    nxt = s.next
    zero = s.residual.sum() * 0.0
    dynamic = has_dynamic(s.dynamic, nxt.dynamic, cfg.min_dynamic_points)
    return {
        "chamfer": cfg.chamfer_weight * chamfer(moved, nxt.index, cfg.chamfer_cap_m, cfg.chamfer_squared),
        "dynamic_chamfer": cfg.dynamic_chamfer_weight * (chamfer(
            moved[s.dynamic], nxt.dynamic_index, cfg.chamfer_cap_m, cfg.chamfer_squared) if dynamic else zero),
        "static": cfg.static_weight * static_term(s.residual, s.dynamic),
        "cluster": cfg.cluster_weight * (max_motion_cluster_term(
            s.source, s.residual, s.cluster, nxt.index, nxt.dynamic, cfg.chamfer_cap_m) if dynamic else zero),
    }
