"""Neighbour search among integer grid cells with pytorch3d's exact semantics (VoteFlow's ``knn_points`` and
``ball_query`` over its pillars' (y, x) cells), vectorised through a dense cell → row map, no pytorch3d.

Both take ``query`` (L, 2) and ``cells`` (P, 2) integer cells (distinct, inside the ``grid`` = (H, W) of the
first and second coordinate) and return (L, k) int64 rows of ``cells``. Distances are squared cell distances,
exact integers (pytorch3d sums float32 squares of whole numbers below 2^24: exact too).

- ``knn_cells``: pytorch3d's ``knn_points``, whose two kernels agree on the distances but not on which of the
  cells tied at the k-th distance they keep (on a real AV2 frame's 0.2 m pillars, k = 8, one pillar in ten
  gets another set), so both are reproduced (``ties``):
  ``"cpu"`` (``knn_cpu.cpp``, a ``std::priority_queue`` of (d², row)): the k smallest (d², row) pairs, ties
  to the lower rows, ascending;
  ``"cuda"`` (``knn.cu``, ``MinK``): the rows scanned in order into k slots, a new row replacing the slot of
  the current maximum only when strictly nearer, the maximum's slot then re-found as the first slot holding
  the largest distance (kept as it is when no slot holds a larger one); slot order (its unsorted output).
  Either way a cloud of fewer than k cells pads with row 0 (pytorch3d's zero-filled output: the padding *is*
  a real row).
- ``ball_query_cells``: pytorch3d's ``ball_query`` (CPU and CUDA alike): the first k rows, in row order, with
  d² < radius² (strict; radius² rounded to float32 as pytorch3d does), padded with −1. The first k by row, not
  the nearest k: with more than k cells in the ball, which ones are kept depends on how the rows are ordered.

Search: a (2r+1)² window around each query, r doubling (2, 4, 8, …) for the queries whose answer the window
cannot prove (k-th candidate at d² ≥ (r+1)², the nearest distance outside it), until the window is as large as
the cloud, where the rest are compared with every cell.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch

try:   # a dependency; without it the same scan runs as Python (slow, for small clouds only)
    import numba
except ImportError:  # pragma: no cover
    numba = None

KnnTies = Literal["cpu", "cuda"]

# Queries × window cells examined at once (int64 candidates: ~32 MB a chunk).
_CHUNK_ELEMENTS = 1 << 22


def _cell_map(cells: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(H·W,) int64 row of ``cells`` at each grid cell, −1 where none."""
    H, W = grid
    if cells.numel() and (cells.min() < 0 or (cells[:, 0] >= H).any() or (cells[:, 1] >= W).any()):
        raise ValueError(f"cells must lie inside the {H} × {W} grid")
    flat = cells[:, 0] * W + cells[:, 1]
    table = torch.full((H * W,), -1, dtype=torch.int64, device=cells.device)
    table[flat] = torch.arange(len(cells), device=cells.device)
    if int((table >= 0).sum()) != len(cells):
        raise ValueError("cells must be distinct (one row per grid cell)")
    return table


def _window(query: torch.Tensor, table: torch.Tensor, grid: tuple[int, int], r: int):
    """Rows (Lc, (2r+1)²) of the cells in each query's window (−1: none) and their squared distances."""
    H, W = grid
    d = torch.arange(-r, r + 1, device=query.device)
    dy, dx = d.repeat_interleave(len(d)), d.repeat(len(d))          # raster order: dy outer, dx inner
    y, x = query[:, :1] + dy, query[:, 1:] + dx
    inside = (y >= 0) & (y < H) & (x >= 0) & (x < W)
    rows = torch.where(inside, table[(y.clamp(0, H - 1) * W + x.clamp(0, W - 1))], -1)
    return rows, (dy * dy + dx * dx).expand_as(rows)


def _chunks(n: int, width: int):
    step = max(1, _CHUNK_ELEMENTS // max(1, width))
    for lo in range(0, n, step):
        yield lo, min(n, lo + step)


def _mink_scan(query: np.ndarray, cells: np.ndarray, k: int) -> np.ndarray:
    """pytorch3d's CUDA ``MinK`` over every cell in row order, for each query (module doc)."""
    out = np.zeros((query.shape[0], k), dtype=np.int64)
    keys = np.empty(k, dtype=np.int64)
    for i in range(query.shape[0]):
        size, max_key, max_slot = 0, 0, 0
        for j in range(cells.shape[0]):
            dy, dx = query[i, 0] - cells[j, 0], query[i, 1] - cells[j, 1]
            d = dy * dy + dx * dx
            if size < k:
                keys[size] = d
                out[i, size] = j
                if size == 0 or d > max_key:
                    max_key, max_slot = d, size
                size += 1
            elif d < max_key:
                keys[max_slot] = d
                out[i, max_slot] = j
                max_key = d            # max_slot stays unless a slot holds more
                for s in range(k):
                    if keys[s] > max_key:
                        max_key, max_slot = keys[s], s
    return out


if numba is not None:
    _mink_scan = numba.njit(cache=True, nogil=True)(_mink_scan)


def knn_cells(query: torch.Tensor, cells: torch.Tensor, k: int, grid: tuple[int, int],
              ties: KnnTies = "cpu") -> torch.Tensor:
    """pytorch3d ``knn_points`` semantics (module doc): (L, k) rows, row-0 padding; ``ties`` "cpu": ascending
    (d², row); "cuda": the CUDA kernel's set, in its slot order."""
    if ties == "cuda":
        _cell_map(cells.long(), grid)                                    # the same checks
        q, c = (t.long().cpu().numpy() for t in (query, cells))
        return torch.from_numpy(_mink_scan(np.ascontiguousarray(q), np.ascontiguousarray(c), k)).to(query.device)
    if ties != "cpu":
        raise ValueError(f"ties must be 'cpu' or 'cuda', got {ties!r}")
    query, cells = query.long(), cells.long()
    L, P = len(query), len(cells)
    out = torch.zeros((L, k), dtype=torch.int64, device=query.device)
    if L == 0 or P == 0:
        return out
    table = _cell_map(cells, grid)
    todo = torch.arange(L, device=query.device)
    big = torch.iinfo(torch.int64).max
    r = max(2, math.ceil((math.sqrt(k) - 1) / 2))    # a window holds at least k cells
    while todo.numel():
        width = (2 * r + 1) ** 2
        if width >= P:     # a window as large as the cloud: compare with every cell instead
            for lo, hi in _chunks(len(todo), P):
                at = todo[lo:hi]
                d2 = ((query[at, None, :] - cells[None]) ** 2).sum(-1)
                out[at, :min(k, P)] = (d2 * P + torch.arange(P, device=query.device)).topk(
                    min(k, P), dim=1, largest=False, sorted=True).values % P
            break
        proven = []
        for lo, hi in _chunks(len(todo), width):
            at = todo[lo:hi]
            rows, d2 = _window(query[at], table, grid, r)
            # one sortable key per candidate: (d², row); no cell = past every real one
            key = torch.where(rows >= 0, d2 * P + rows, big)
            best = key.topk(k, dim=1, largest=False, sorted=True).values
            # proven: k cells found, the k-th nearer than anything outside the window (d² ≥ (r + 1)²)
            ok = (best[:, -1] < big) & (best[:, -1] // P < (r + 1) ** 2)
            out[at[ok]] = best[ok] % P
            proven.append(ok)
        todo = todo[~torch.cat(proven)]
        r *= 2
    return out


def ball_query_cells(query: torch.Tensor, cells: torch.Tensor, k: int, radius: float,
                     grid: tuple[int, int]) -> torch.Tensor:
    """pytorch3d ``ball_query`` semantics (module doc): (L, k) rows, the first k in row order with d² < radius²,
    −1 padding."""
    query, cells = query.long(), cells.long()
    L = len(query)
    out = torch.full((L, k), -1, dtype=torch.int64, device=query.device)
    if L == 0 or len(cells) == 0:
        return out
    radius2 = float(torch.tensor(radius, dtype=torch.float32) ** 2)   # pytorch3d: radius * radius in float
    r = max(0, math.ceil(math.sqrt(radius2)) - 1)                      # |Δ| ≤ r on each axis inside the ball
    table = _cell_map(cells, grid)
    width = (2 * r + 1) ** 2
    big = torch.iinfo(torch.int64).max
    for lo, hi in _chunks(L, width):
        rows, d2 = _window(query[lo:hi], table, grid, r)
        key = torch.where((rows >= 0) & (d2 < radius2), rows, big)
        kk = min(k, width)
        first = key.topk(kk, dim=1, largest=False, sorted=True).values   # lowest rows first = the scan order
        out[lo:hi, :kk] = torch.where(first < big, first, -1)
    return out
