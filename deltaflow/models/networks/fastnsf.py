"""Fast Neural Scene Flow (Li et al., ICCV 2023), as OpenSceneFlow runs it (``src/models/fastnsf.py``).

NSFP's per-sample optimisation (deltaflow/models/networks/nsfp.py: the same MLP prior 3 → 128 ×8 → 3, Adam
lr 8e-3, ≤ 5000 iterations, early stop after 30 iterations without a drop of 5e-5, the weights of the lowest
loss kept) with FastNSF's objective: no Chamfer both ways and no inverse prior, only the distance from each
warped point p + f(p) to the nearest point of P_t,

    loss = mean_p  d(p + f(p), P_t)        (metres, not squared, not truncated)

The reference reads d from a distance transform precomputed on a 0.1 m grid (``grid_factor`` 10: P_t snapped
to cell centres, FastGeodis' one-pass raster approximation of the Euclidean distance) and interpolates it
trilinearly. Here d is the exact nearest-neighbour distance from the losses' KD-tree (CPU) or chunked
``torch.cdist`` (GPU), queried each iteration: the same field without the grid's discretisation (up to
0.087 m at the snapped points) and without the grid's memory (1026 × 1026 × 62 cells for ±51.2 m × [−3, 3] m,
and a 15 s transform on this host per sample, a quarter of the one-minute budget). The gradient is the unit
vector from the nearest point, as the grid's is away from its cell boundaries.

On a CPU the published settings cost about 0.5–1 s per iteration on a 100k-point pair (preset
``fastnsf-published``, 277 s on one thread); the ``fastnsf`` preset fits the prior to 16,384 random points of
each frame (it still predicts every point: 54 s, and on the real AV2 pair a closer fit), ``fastnsf-fast`` to
8192 and stops after 10 iterations without progress.
"""
from __future__ import annotations

from typing import Literal

import torch

from deltaflow.losses.chamfer import CloudIndex
from deltaflow.models.networks.nsfp import NSFP, PriorOptimisationConfig, nearest_index
from deltaflow.models.registry import register


class FastNSFConfig(PriorOptimisationConfig):
    """Defaults = the reference's FastNSF (``itr_num`` 5000, lr 8e-3, ``min_delta`` 5e-5, patience 30,
    128 × 8 ReLU prior, ±51.2 m × [−3, 3] m)."""

    name: Literal["fastnsf"] = "fastnsf"


def nearest_distance(query: torch.Tensor, ref: torch.Tensor, method, tree=None) -> torch.Tensor:
    """‖q − nn(q)‖ for every query row, differentiable in ``query`` (the assignment is found without gradient)."""
    return torch.linalg.vector_norm(query - ref[nearest_index(query, ref, method, tree)], dim=1)


class FastNSF(NSFP):
    def __init__(self, config: FastNSFConfig | None = None):
        super().__init__(config or FastNSFConfig())

    def objective(self, fit0, fit1, net, net_inv, method):
        tree = CloudIndex(fit1.detach()) if method == "kdtree" else None

        def loss():
            return nearest_distance(fit0 + net(fit0), fit1, method, tree).mean()
        return loss, list(net.parameters())


register(FastNSFConfig, FastNSF)
