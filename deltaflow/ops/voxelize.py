"""Dynamic voxelization (SPEC §2.1): c = floor((p − min) / voxel) per axis, kept iff 0 ≤ c < grid.

Coordinates are integer ``[b, x, y, z]`` rows; voxels are identified by one int64 linear key
``((b·X + x)·Y + y)·Z + z`` so that sorting keys sorts voxels lexicographically by (b, x, y, z),
the order the reference's sparse COO coalesce produces. No dense grid is ever allocated.

The kept points of a frame are listed voxel by voxel (ascending row within a voxel): per-voxel sums
then read contiguous rows and per-voxel values are broadcast to points in memory order, which is
what makes the per-frame encoder cheap enough for many frames.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

from deltaflow.ops.grouping import KeyGroups, group_keys
from deltaflow.ops.scatter import Segments


@dataclass
class VoxelAssignment:
    """Which voxel each in-range point falls in, for one frame of a batch."""

    kept: torch.Tensor            # (N,) bool: finite and inside the grid
    kept_rows: torch.Tensor       # (K,) int64 rows of the kept points, voxel by voxel (ascending within one)
    point_to_voxel: torch.Tensor  # (K,) int64 non-decreasing row into voxel_coords / voxel_keys
    voxel_keys: torch.Tensor      # (V,) int64 sorted linear keys
    voxel_cells: torch.Tensor     # (V, D) spatial cell of each voxel, whole numbers in the points' dtype
    voxel_batch: torch.Tensor     # (V,) int64 sample of each voxel
    num_points: torch.Tensor      # (V,) int64 points per voxel
    segments: Segments            # the kept points grouped by voxel, for per-voxel sums and means

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_keys.numel())

    @cached_property
    def voxel_coords(self) -> torch.Tensor:
        """(V, 1 + D) int64 [b, x, y, z], sorted by key."""
        return torch.cat([self.voxel_batch[:, None], self.voxel_cells.to(torch.int64)], dim=1)

    @property
    def point_coords(self) -> torch.Tensor:
        """(K, 4) int64 [b, x, y, z] of the kept points (in ``kept_rows`` order)."""
        return self.voxel_coords[self.point_to_voxel]


def linear_keys(coords: torch.Tensor, spatial_shape: tuple[int, ...]) -> torch.Tensor:
    """int64 key of ``[b, c_0, …, c_{D−1}]`` rows (row-major over ``spatial_shape``)."""
    coords = coords.to(torch.int64)
    key = coords[:, 0]
    for d, size in enumerate(spatial_shape):
        key = key * int(size) + coords[:, d + 1]
    return key


def key_strides(spatial_shape: tuple[int, ...]) -> list[int]:
    """How much a linear key grows per unit step along each spatial axis (row-major)."""
    strides = [1] * len(spatial_shape)
    for d in range(len(spatial_shape) - 2, -1, -1):
        strides[d] = strides[d + 1] * int(spatial_shape[d + 1])
    return strides


def coords_from_keys(keys: torch.Tensor, spatial_shape: tuple[int, ...]) -> torch.Tensor:
    cols = []
    rest = keys
    for size in reversed(spatial_shape):
        cols.append(rest % int(size))
        rest = rest // int(size)
    cols.append(rest)
    return torch.stack(cols[::-1], dim=1)


def point_voxel_coords(
    points: torch.Tensor,
    voxel_size: tuple[float, ...],
    range_min: tuple[float, ...],
    grid_size: tuple[int, ...],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point voxel coordinates (N, D) as whole floats of the points' dtype, and the in-grid mask (N,).

    The arithmetic is the reference's (float32 ``floor((p − min) / voxel)``), so points on a voxel
    border land in the same voxel as there. NaN and ±Inf coordinates fail the range test (every
    comparison with NaN is false), so they are never kept. Rows of non-kept points are meaningless.
    """
    dev, dt = points.device, points.dtype
    vs = torch.tensor(voxel_size, dtype=dt, device=dev)
    lo = torch.tensor(range_min, dtype=dt, device=dev)
    c = torch.sub(points, lo).div_(vs).floor_()
    inside = None
    for d, size in enumerate(grid_size):  # column by column: faster than a (N, D) compare + all(dim=1)
        col = c[:, d]
        ok = (col >= 0) & (col < size)
        inside = ok if inside is None else inside & ok
    return c, inside


def _kept_point_keys(cells: torch.Tensor, batch: torch.Tensor | None, grid_size: tuple[int, ...]) -> torch.Tensor:
    """Linear keys of kept points from their whole-float cells: int32 when every key of the batch fits
    (any grid of < 2³¹ cells per batch on CPU), which halves the cost of the sort; int64 otherwise."""
    num_batches = int(batch.max()) + 1 if batch is not None and batch.numel() else 1
    cells_per_sample = 1
    for size in grid_size:
        cells_per_sample *= int(size)
    dtype = torch.int32 if num_batches * cells_per_sample < 2**31 and cells.device.type == "cpu" else torch.int64
    strides = key_strides(grid_size)
    if cells_per_sample <= 2**24 and cells.dtype == torch.float32:
        # Whole numbers below 2²⁴ and their sums are exact in float32: one matrix-vector product.
        key = torch.mv(cells, torch.tensor(strides, dtype=cells.dtype, device=cells.device)).to(dtype)
    else:
        key = (cells.to(dtype) * torch.tensor(strides, dtype=dtype, device=cells.device)).sum(1, dtype=dtype)
    if num_batches > 1:
        key += batch.to(dtype) * cells_per_sample
    return key


def voxelize(
    points: torch.Tensor,
    batch_index: torch.Tensor | None,
    voxel_size: tuple[float, float, float],
    point_cloud_range: tuple[float, ...],
    grid_size: tuple[int, int, int],
) -> VoxelAssignment:
    """Assign (N, 3) points of a concatenated batch to voxels (kept points listed voxel by voxel);
    ``batch_index`` (N,) is the sample of each point, or None for a single sample."""
    c, kept = point_voxel_coords(points[:, :3], voxel_size, point_cloud_range[:3], grid_size)
    rows = torch.nonzero(kept).squeeze(1)
    cells = c.index_select(0, rows)
    batch = None if batch_index is None else batch_index.index_select(0, rows)
    groups = group_keys(_kept_point_keys(cells, batch, grid_size))
    # Re-expressed over the voxel-ordered points, each voxel's points are one contiguous run.
    ordered = KeyGroups(groups.unique, groups.counts, torch.arange(rows.numel(), device=rows.device),
                        groups.group_of_sorted, groups.starts)
    first = groups.first  # a point of each voxel: its cell is the voxel's (no key division)
    return VoxelAssignment(
        kept=kept,
        kept_rows=rows.index_select(0, groups.order),
        point_to_voxel=groups.group_of_sorted,
        voxel_keys=groups.unique,
        voxel_cells=cells.index_select(0, first),
        voxel_batch=(torch.zeros(first.numel(), dtype=torch.int64, device=first.device) if batch is None
                     else batch.index_select(0, first)),
        num_points=groups.counts,
        segments=Segments(ordered),
    )


def lookup_keys(sorted_keys: torch.Tensor, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row of each ``query`` key in ``sorted_keys`` and whether it was found (binary search)."""
    if sorted_keys.numel() == 0:
        return torch.zeros_like(query), torch.zeros_like(query, dtype=torch.bool)
    pos = torch.searchsorted(sorted_keys, query)
    pos_c = pos.clamp(max=sorted_keys.numel() - 1)
    found = sorted_keys[pos_c] == query
    return pos_c, found


def features_at_points(keys: torch.Tensor, features: torch.Tensor, vox: VoxelAssignment) -> torch.Tensor:
    """(K, C) the row of ``features`` (one per sparse site, identified by ``keys`` in any order) of the
    voxel of each kept point of ``vox``: looked up once per voxel, then gathered per point."""
    sorted_keys, order = torch.sort(keys)
    pos, found = lookup_keys(sorted_keys, vox.voxel_keys)
    if not bool(found.all()):  # pragma: no cover - callers pass outputs that keep every input site
        raise RuntimeError("internal error: a voxel of the frame is missing from the sparse output")
    return features.index_select(0, order[pos].index_select(0, vox.point_to_voxel))
