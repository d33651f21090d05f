"""VoteFlow's Hough voting layer in pure PyTorch (the reference's CUDA op ``im2ht``, OpenSceneFlow
``voteflow_plugin/hough_transformation``), forward and backward, on any device.

Definition (the CUDA kernel's, element for element): for every sample b, every query l, every source
neighbour j < m of that query (``idxs_src[b, l, j]``, a point of the source cloud; < 0 = none), every
destination candidate k < n of that source point (``idxs_dst[b, src, k]``, a point of the destination cloud;
< 0 = none), and every channel c, the feature ``feats[b, src, k, c]`` is added to the bin

    vol[b, l, c, Δy + h // 2, Δx + w // 2],   (Δy, Δx) = voxel(dst) − voxel(src),

where ``voxels_src[b, i] = (y, x)`` and ``voxels_dst[b, i] = (y, x)`` are the points' integer cells (the
reference's Z-Y-X order: y first). Votes are dropped where either cell has a negative coordinate or the bin
falls outside the h × w volume. Indices and cells arrive as floats in the reference and are truncated to
integers as its kernel's ``int`` casts do. The backward is the adjoint: each bin's gradient flows back to
every feature that voted into it, ``grad_feats[b, src, k, c] += grad_vol[b, l, c, bin]``.

The CUDA op adds with ``atomicAdd`` in no fixed order; here the votes are summed by ``index_add_`` (on the
CPU: in index order, the same bits at any thread count).
"""
from __future__ import annotations

import torch


def _as_index(t: torch.Tensor) -> torch.Tensor:
    """The reference's ``int`` cast of a float index or cell (truncation toward zero)."""
    return t.long() if not t.is_floating_point() else torch.trunc(t).long()


def hough_votes(feats: torch.Tensor, voxels_src: torch.Tensor, voxels_dst: torch.Tensor, idxs_src: torch.Tensor,
                idxs_dst: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, L, C, h, w) vote volume (module doc). ``feats`` (B, P, n, C): per source point and destination
    candidate; ``voxels_src`` (B, P, 2), ``voxels_dst`` (B, Q, 2): (y, x) cells; ``idxs_src`` (B, L, m);
    ``idxs_dst`` (B, P, n). Differentiable in ``feats``."""
    if feats.dim() != 4 or idxs_src.dim() != 3 or idxs_dst.dim() != 3:
        raise ValueError(f"hough_votes: feats must be (B, P, n, C), idxs_src (B, L, m) and idxs_dst (B, P, n); got "
                         f"{tuple(feats.shape)}, {tuple(idxs_src.shape)}, {tuple(idxs_dst.shape)}")
    B, P, n, C = feats.shape
    L, m = idxs_src.shape[1], idxs_src.shape[2]
    if idxs_dst.shape != (B, P, n):
        raise ValueError(f"hough_votes: idxs_dst must be (B, P, n) = {(B, P, n)}, got {tuple(idxs_dst.shape)}")
    if h < 1 or w < 1:
        raise ValueError(f"hough_votes: the volume must be at least 1 × 1, got {h} × {w}")
    dev = feats.device
    src = _as_index(idxs_src)                                        # (B, L, m)
    ok_src = (src >= 0) & (src < P)
    src_c = torch.where(ok_src, src, torch.zeros_like(src))
    bidx = torch.arange(B, device=dev).view(B, 1, 1)
    dst = _as_index(idxs_dst)[bidx, src_c]                           # (B, L, m, n)
    Q = voxels_dst.shape[1]
    ok = ok_src[..., None] & (dst >= 0) & (dst < Q)
    dst_c = torch.where(ok, dst, torch.zeros_like(dst))
    cell_src = _as_index(voxels_src)[bidx, src_c]                    # (B, L, m, 2)
    cell_dst = _as_index(voxels_dst)[bidx[..., None], dst_c]         # (B, L, m, n, 2)
    ok &= (cell_src >= 0).all(-1)[..., None] & (cell_dst >= 0).all(-1)
    bin_y = cell_dst[..., 0] - cell_src[..., None, 0] + h // 2
    bin_x = cell_dst[..., 1] - cell_src[..., None, 1] + w // 2
    ok &= (bin_y >= 0) & (bin_y < h) & (bin_x >= 0) & (bin_x < w)
    # one row per vote: its (b, l) volume cell and the voting feature row feats[b, src, k]
    b_i, l_i, j_i, k_i = ok.nonzero(as_tuple=True)
    cell = ((b_i * L + l_i) * h + bin_y[b_i, l_i, j_i, k_i]) * w + bin_x[b_i, l_i, j_i, k_i]
    rows = feats[b_i, src_c[b_i, l_i, j_i], k_i]                     # (V, C), differentiable
    vol = feats.new_zeros(B * L * h * w, C).index_add(0, cell, rows)
    return vol.view(B, L, h, w, C).permute(0, 1, 4, 2, 3)


def hough_votes_pooled(feats: torch.Tensor, voxels_src: torch.Tensor, voxels_dst: torch.Tensor,
                       idxs_src: torch.Tensor, idxs_dst: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``hough_votes``, computed the cheap way when the queries' neighbours overlap (VoteFlow: every pillar
    gathers its m nearest pillars' votes): each source point's own votes first, (B, P, C, h, w) images, then
    each query's volume as the sum, neighbour j = 0, 1, … in turn, of its neighbours' images (a neighbour < 0
    or ≥ P adds nothing). Same definition, m times fewer scattered votes; the float sums group per source point
    (the CUDA op's ``atomicAdd`` order is unspecified anyway). Differentiable in ``feats``."""
    B, P = feats.shape[:2]
    own_idx = torch.arange(P, device=feats.device).view(1, P, 1).expand(B, P, 1)
    own = hough_votes(feats, voxels_src, voxels_dst, own_idx, idxs_dst, h, w)      # (B, P, C, h, w)
    src = _as_index(idxs_src)                                                      # (B, L, m)
    ok = (src >= 0) & (src < P)
    src = torch.where(ok, src, torch.zeros_like(src))
    bidx = torch.arange(B, device=feats.device).view(B, 1)
    vol = None
    for j in range(src.shape[2]):
        term = own[bidx, src[:, :, j]] * ok[:, :, j, None, None, None].to(own.dtype)
        vol = term if vol is None else vol + term
    if vol is None:
        return own.new_zeros((B, src.shape[1]) + own.shape[2:])
    return vol
