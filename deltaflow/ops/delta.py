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
    frame = torch.cat([torch.full((len(k),), f, dtype=torch.int64, device=k.device) for f, k in enumerate(keys)])
    return sparse_delta_rows(torch.cat(keys), torch.cat(feats), frame, len(keys), decay)


def sparse_delta_rows(keys: torch.Tensor, feats: torch.Tensor, frame: torch.Tensor, num_frames: int,
                      decay: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The same over concatenated rows: ``frame[i]`` (0 = oldest) says which frame row i belongs to."""
    coefs = torch.tensor(delta_coefficients(num_frames, decay), dtype=feats.dtype, device=feats.device)
    groups = group_keys(keys)
    return groups.unique, Segments(groups).sum(feats, weights=coefs[frame])
