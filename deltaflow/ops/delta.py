"""The sparse Δ scheme of ΔFlow (paper Eq. 3, SPEC §2.4).

    D_Δ = Σ_{n=1..N} λ^{n−1} (D_t − D_{t−n}) / N,   N = num_frames − 1,

over the union of the frames' active voxels; a voxel absent in a frame has D = 0 there (so zeros
are kept). Expanding the sum: D_Δ = c_t·D_t − Σ_n (λ^{n−1}/N)·D_{t−n} with c_t = Σ_n λ^{n−1}/N, which
is one reduce-by-key over the concatenated (key, weighted feature) rows: O(V log V), and the feature
size stays C whatever N is.
"""
from __future__ import annotations

import torch

from deltaflow.ops.grouping import group_keys
from deltaflow.ops.scatter import Segments


def delta_coefficients(num_frames: int, decay: float) -> list[float]:
    """Weight of each frame's voxel features, oldest → newest (the last is P_t)."""
    n_hist = num_frames - 1
    if n_hist < 1:
        raise ValueError(f"the Δ scheme needs at least 2 frames, got {num_frames}")
    hist = [-(decay ** (n - 1)) / n_hist for n in range(n_hist, 0, -1)]  # P_{t−N} … P_{t−1}
    return hist + [-sum(hist)]


def sparse_delta(
    keys: list[torch.Tensor], feats: list[torch.Tensor], decay: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Δ features over the union of voxels.

    ``keys[f]`` (V_f,) int64 voxel keys and ``feats[f]`` (V_f, C) voxel features of frame f, oldest →
    newest. Returns ``(union_keys sorted ascending, delta_features (U, C))``.
    """
    if len(keys) != len(feats):
        raise ValueError("keys and feats must have one entry per frame")
    dtype, dev = feats[0].dtype, feats[0].device
    coefs = torch.tensor(delta_coefficients(len(keys), decay), dtype=dtype, device=dev)
    weights = torch.repeat_interleave(coefs, torch.tensor([len(k) for k in keys], device=dev))
    groups = group_keys(torch.cat(keys))  # sorted as int32 offsets when the keys span < 2³¹
    return groups.unique, Segments(groups).sum(torch.cat(feats), weights=weights)
