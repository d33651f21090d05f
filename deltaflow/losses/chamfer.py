"""Nearest neighbours and the truncated Chamfer distance, on CPU without a CUDA extension.

The neighbour search runs on a scipy KD-tree over detached coordinates (it is piecewise constant, so
no gradient is lost); the distances are then recomputed in torch from the matched pairs, so the
gradient reaches the moved points in both directions. Works for tensors on any device (the search
copies the coordinates to the CPU).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree


def nearest(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(Q,) int64 index into ``ref`` (R ≥ 1, 3) of the nearest point to each ``query`` point."""
    if len(ref) == 0:
        raise ValueError("nearest: empty reference cloud")
    if len(query) == 0:
        return torch.zeros(0, dtype=torch.int64, device=query.device)
    tree = cKDTree(ref.detach().cpu().numpy().astype(np.float64))
    _, idx = tree.query(query.detach().cpu().numpy().astype(np.float64), k=1)
    return torch.from_numpy(np.asarray(idx, dtype=np.int64)).to(query.device)


def pair_distance(a: torch.Tensor, b: torch.Tensor, squared: bool) -> torch.Tensor:
    d2 = ((a - b) ** 2).sum(dim=-1)
    # sqrt of 0 has an infinite derivative: clamp keeps the gradient finite (0 at coincident points).
    return d2 if squared else d2.clamp(min=1e-12).sqrt()


def capped_mean(dist: torch.Tensor, cap_dist: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``dist`` over the points whose (unsquared) distance is within the cap; 0 when none."""
    keep = torch.ones_like(dist, dtype=torch.bool) if cap_dist is None else cap_dist
    if not bool(keep.any()):
        return dist.sum() * 0.0
    return dist[keep].mean()


def chamfer(src: torch.Tensor, tgt: torch.Tensor, cap_m: float | None = 2.0, squared: bool = True) -> torch.Tensor:
    """Truncated Chamfer distance between ``src`` (moved points, with gradient) and ``tgt``, both ways:
    mean over ``src`` of the distance to its nearest ``tgt`` point plus the same from ``tgt`` to ``src``,
    each mean taken over the pairs not farther apart than ``cap_m`` metres (None: no cap). ``squared``:
    squared distances (as the reference's Chamfer kernel returns them). 0 when a cloud is empty."""
    if len(src) == 0 or len(tgt) == 0:
        return src.sum() * 0.0
    fwd = src - tgt[nearest(src, tgt)]
    bwd = tgt - src[nearest(tgt, src)]
    total = src.new_zeros(())
    for diff in (fwd, bwd):
        d2 = (diff ** 2).sum(dim=-1)
        within = None if cap_m is None else d2 <= cap_m * cap_m
        total = total + capped_mean(d2 if squared else d2.clamp(min=1e-12).sqrt(), within)
    return total
