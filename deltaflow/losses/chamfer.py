"""Nearest neighbours and the truncated Chamfer distance, on CPU without a CUDA extension.

The neighbour search runs on a KD-tree (pykdtree: exact, about twice as fast per query as scipy's
cKDTree on LiDAR sweeps) over detached coordinates (it is piecewise constant, so
no gradient is lost); the distances are then recomputed in torch from the matched pairs, so the
gradient reaches the moved points in both directions. Works for tensors on any device (the search
copies the coordinates to the CPU).

A target frame is searched several times per step (Chamfer, dynamic Chamfer, the cluster terms'
raw distances): ``CloudIndex`` builds its tree once and serves them all. NSFP's test-time Chamfer
(models/nsfp.py) searches its two fixed clouds through it as well.
"""
from __future__ import annotations

import numpy as np
import torch
from pykdtree.kdtree import KDTree


class CloudIndex:
    """A KD-tree over one cloud (R, 3), built once, searched in float64 (exact for float32 input)."""

    def __init__(self, points: torch.Tensor):
        self.points = points
        self._tree = KDTree(np.ascontiguousarray(points.detach().cpu().numpy(), dtype=np.float64)) if len(points) else None

    def __len__(self) -> int:
        return len(self.points)

    def query(self, query: torch.Tensor, cap_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(squared distance, index) of each query point's nearest point, float64 / int64 numpy arrays.
        With ``cap_m``, a point with no neighbour that close (≤ cap_m, as the reference's ``<=``) gets
        distance inf and index len(self) — the search stops early there, which makes the capped
        Chamfer cheap."""
        if self._tree is None:
            raise ValueError("nearest: empty reference cloud")
        if len(query) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        bound = None if cap_m is None else np.nextafter(float(cap_m), np.inf)   # the tree's bound is strict
        # OpenMP threads: OMP_NUM_THREADS, as torch's default intra-op pool
        d2, idx = self._tree.query(np.ascontiguousarray(query.detach().cpu().numpy(), dtype=np.float64), k=1,
                                   distance_upper_bound=bound, sqr_dists=True)
        d2, idx = np.asarray(d2, dtype=np.float64), np.asarray(idx, dtype=np.int64)
        if cap_m is not None:
            far = d2 > float(cap_m) ** 2
            d2[far], idx[far] = np.inf, len(self)
        return d2, idx


def nearest(query: torch.Tensor, ref: torch.Tensor | CloudIndex) -> torch.Tensor:
    """(Q,) int64 index into ``ref`` (R ≥ 1, 3) of the nearest point to each ``query`` point."""
    index = ref if isinstance(ref, CloudIndex) else CloudIndex(ref)
    return torch.from_numpy(index.query(query)[1]).to(query.device)


def _one_way(src: torch.Tensor, tgt: CloudIndex, cap_m: float | None, squared: bool) -> torch.Tensor:
    """Mean over ``src`` of the (squared) distance to the nearest ``tgt`` point, over the pairs within
    ``cap_m``; 0 (still differentiable) when there are none. The gradient reaches whichever of ``src``
    and ``tgt.points`` has one, through the matched pairs."""
    _, idx = tgt.query(src, cap_m)
    keep = torch.from_numpy(idx < len(tgt)).to(src.device)
    if not bool(keep.any()):
        return src.sum() * 0.0
    matched = tgt.points[torch.from_numpy(idx[idx < len(tgt)]).to(src.device)]
    d2 = ((src[keep] - matched) ** 2).sum(dim=-1)
    # sqrt of 0 has an infinite derivative: clamp keeps the gradient finite (0 at coincident points).
    return (d2 if squared else d2.clamp(min=1e-12).sqrt()).mean()


def chamfer(src: torch.Tensor, tgt: torch.Tensor | CloudIndex, cap_m: float | None = 2.0,
            squared: bool = True) -> torch.Tensor:
    """Truncated Chamfer distance between ``src`` (moved points, with gradient) and ``tgt`` (a cloud or
    its ``CloudIndex``), both ways: mean over ``src`` of the distance to its nearest ``tgt`` point plus
    the same from ``tgt`` to ``src``, each mean taken over the pairs not farther apart than ``cap_m``
    metres (None: no cap). ``squared``: squared distances (as the reference's Chamfer kernel returns
    them). 0 when a cloud is empty."""
    tgt_index = tgt if isinstance(tgt, CloudIndex) else CloudIndex(tgt)
    if len(src) == 0 or len(tgt_index) == 0:
        return src.sum() * 0.0
    # backward: from the target points (constants) to their nearest moved points
    return _one_way(src, tgt_index, cap_m, squared) + _one_way(tgt_index.points, CloudIndex(src), cap_m, squared)
