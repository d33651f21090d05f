"""SeFlow++'s self-supervised loss (Zhang et al., HiMo, 2025: OpenSceneFlow ``seflowppLoss``), on one sample.

SeFlow's four terms (deltaflow/losses/seflow.py) with the motion also checked backwards in time: under
constant velocity a point of P_{t−1} at its static position q was at q − ΔF one frame earlier, so

* ``chamfer`` = ½ [Chamfer(q + ΔF, P_t) + Chamfer(q − ΔF, P_{t−2})], each capped as SeFlow's;
* ``dynamic_chamfer`` = ½ [the same between dynamic points]: the forward half when both P_{t−1} and P_t have
  more than ``min_dynamic_points`` dynamic points, the backward half when P_{t−2} has more too (the
  reference's two conditions);
* ``static`` and ``cluster`` exactly as SeFlow's (the cluster target comes from P_t only).

P_{t−2} is the history frame one frame before P_{t−1}. At the start of a log, where that frame is a clamped
repeat of P_{t−1} (no information about the past), the backward halves are left out and the forward terms
count whole, so that the loss keeps its scale (the reference samples only frames with a real P_{t−2}).
"""
from __future__ import annotations

from deltaflow.losses.chamfer import chamfer
from deltaflow.losses.config import SelfSupervisedLossConfig
from deltaflow.losses.seflow import has_dynamic, max_motion_cluster_term, static_term


def seflowpp_terms(s, cfg: SelfSupervisedLossConfig) -> dict:
    nxt, zero = s.next, s.residual.sum() * 0.0
    prev = next((h for h in s.history if h.offset == -1.0), None)
    forward, backward = s.source + s.residual, s.source - s.residual
    cap, sq = cfg.chamfer_cap_m, cfg.chamfer_squared
    dynamic = has_dynamic(s.dynamic, nxt.dynamic, cfg.min_dynamic_points)
    cham = chamfer(forward, nxt.index, cap, sq)
    dyn = chamfer(forward[s.dynamic], nxt.dynamic_index, cap, sq) if dynamic else zero
    if prev is not None:
        cham = (cham + chamfer(backward, prev.index, cap, sq)) / 2
        back_dynamic = dynamic and int(prev.dynamic.sum()) > cfg.min_dynamic_points
        dyn = (dyn + (chamfer(backward[s.dynamic], prev.dynamic_index, cap, sq) if back_dynamic else zero)) / 2
    return {
        "chamfer": cfg.chamfer_weight * cham,
        "dynamic_chamfer": cfg.dynamic_chamfer_weight * dyn,
        "static": cfg.static_weight * static_term(s.residual, s.dynamic),
        "cluster": cfg.cluster_weight * (max_motion_cluster_term(
            s.source, s.residual, s.cluster, nxt.index, nxt.dynamic, cfg.chamfer_cap_m) if dynamic else zero),
    }
