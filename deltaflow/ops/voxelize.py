"""Dynamic voxelization (SPEC §2.1): c = floor((p − min) / voxel) per axis, kept iff 0 ≤ c < grid.

Coordinates are integer ``[b, x, y, z]`` rows; voxels are identified by one int64 linear key
``((b·X + x)·Y + y)·Z + z`` so that sorting keys sorts voxels lexicographically by (b, x, y, z),
the order the reference's sparse COO coalesce produces. No dense grid is ever allocated.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from deltaflow.ops.grouping import group_keys
from deltaflow.ops.scatter import Segments


@dataclass
class VoxelAssignment:
    """Which voxel each in-range point falls in, for one frame of a batch."""

    kept: torch.Tensor            # (N,) bool: finite and inside the grid
    kept_rows: torch.Tensor       # (K,) int64 rows of the kept points (``nonzero(kept)``)
    point_to_voxel: torch.Tensor  # (K,) int64 row into voxel_coords / voxel_keys
    voxel_coords: torch.Tensor    # (V, 4) int64, sorted by key
    voxel_keys: torch.Tensor      # (V,) int64 sorted linear keys
    num_points: torch.Tensor      # (V,) int64 points per voxel
    segments: Segments            # the kept points grouped by voxel, for per-voxel sums and means

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_keys.numel())

    @property
    def point_coords(self) -> torch.Tensor:
        """(K, 4) int64 [b, x, y, z] of the kept points."""
        return self.voxel_coords[self.point_to_voxel]


def linear_keys(coords: torch.Tensor, spatial_shape: tuple[int, ...]) -> torch.Tensor:
    """int64 key of ``[b, c_0, …, c_{D−1}]`` rows (row-major over ``spatial_shape``)."""
    coords = coords.to(torch.int64)
    key = coords[:, 0]
    for d, size in enumerate(spatial_shape):
        key = key * int(size) + coords[:, d + 1]
    return key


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
    c = torch.floor((points - lo) / vs)
    inside = None
    for d, size in enumerate(grid_size):  # column by column: faster than a (N, D) compare + all(dim=1)
        col = c[:, d]
        ok = (col >= 0) & (col < size)
        inside = ok if inside is None else inside & ok
    return c, inside


def voxelize(
    points: torch.Tensor,
    batch_index: torch.Tensor,
    voxel_size: tuple[float, float, float],
    point_cloud_range: tuple[float, ...],
    grid_size: tuple[int, int, int],
) -> VoxelAssignment:
    """Assign (N, 3) points of a concatenated batch to voxels."""
    c, kept = point_voxel_coords(points[:, :3], voxel_size, point_cloud_range[:3], grid_size)
    kept_rows = torch.nonzero(kept).squeeze(1)
    pc = torch.cat([batch_index.index_select(0, kept_rows)[:, None].to(torch.int64),
                    c.index_select(0, kept_rows).to(torch.int64)], dim=1)
    groups = group_keys(linear_keys(pc, grid_size))
    return VoxelAssignment(
        kept=kept,
        kept_rows=kept_rows,
        point_to_voxel=groups.inverse,
        voxel_coords=pc.index_select(0, groups.first),
        voxel_keys=groups.unique,
        num_points=groups.counts,
        segments=Segments(groups),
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
