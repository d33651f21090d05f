"""SSF's point encoder over the union voxel set of both frames (the reference's dynamic voxeliser and
``DynamicScatterVFE``, SST's dynamic VFE with torch_scatter), with the reference's module names.

Both frames are voxelised on one grid; the union of their occupied voxels, sorted by (b, z, y, x) as the
reference's ``torch.unique`` over ``[b, z, y, x]`` rows sorts it, is the sparse set of the whole network.
Each frame is then encoded over *every* union voxel: a voxel holding none of the frame's points gets one
dummy point at its centre, so that every row exists, and its feature row is set to 0 at the end.
Per point, 9 inputs ``[p, p − mean of the frame's points in its voxel, p − voxel centre]``; two layers of
Linear (no bias) → BatchNorm1d(eps 1e-3, momentum 0.01) → ReLU, each followed by the voxel max; the second
layer reads [point feature | its voxel's max].
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d
from deltaflow.ops.voxelize import coords_from_keys, linear_keys, point_voxel_coords

VFE_CHANNELS = (32, 32)


@dataclass
class FrameVoxels:
    """The points of one frame that the network sees, in ascending row order (batch by batch)."""

    rows: torch.Tensor      # (K,) int64 rows into the frame's points
    points: torch.Tensor    # (K, 3) float32
    voxel: torch.Tensor     # (K,) int64 row of each point's voxel in the union set


@dataclass
class UnionVoxels:
    coords: torch.Tensor            # (V, 4) int64 [b, z, y, x], sorted (the reference's torch.unique order)
    spatial_shape: tuple[int, int, int]   # (Z, Y, X)
    frames: list[FrameVoxels]

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])


def union_voxels(points: list[torch.Tensor], batch_index: list[torch.Tensor | None],
                 exclude: list[torch.Tensor | None], voxel_size, point_cloud_range, grid_size) -> UnionVoxels:
    """Voxelise every frame on one grid (the reference's float32 ``floor((p − min) / voxel)``, kept iff
    inside the grid; ``exclude``d points, e.g. ground, are left out) and index each kept point into the
    union of all frames' voxels. ``grid_size`` is (X, Y, Z)."""
    shape = tuple(int(n) for n in reversed(grid_size))   # (Z, Y, X)
    kept, keys = [], []
    for pts, batch, skip in zip(points, batch_index, exclude):
        cells, inside = point_voxel_coords(pts, voxel_size, point_cloud_range[:3], grid_size)
        if skip is not None:
            inside = inside & ~skip
        rows = torch.nonzero(inside).squeeze(1)
        xyz = cells.index_select(0, rows).to(torch.int64)
        b = (torch.zeros_like(rows) if batch is None else batch.index_select(0, rows))
        keys.append(linear_keys(torch.stack([b, xyz[:, 2], xyz[:, 1], xyz[:, 0]], dim=1), shape))
        kept.append(rows)
    union = torch.unique(torch.cat(keys), sorted=True)
    frames = [FrameVoxels(rows, pts.index_select(0, rows), torch.searchsorted(union, key))
              for rows, pts, key in zip(kept, points, keys)]
    return UnionVoxels(coords_from_keys(union, shape), shape, frames)


def voxel_centres(coords_bzyx: torch.Tensor, voxel_size, range_min, dtype: torch.dtype) -> torch.Tensor:
    """(V, 3) x, y, z centre of ``[b, z, y, x]`` voxels as the reference's VFE computes it: c·v + (v/2 + min),
    the offset folded in double, the product and sum in ``dtype``."""
    dev = coords_bzyx.device
    vs = torch.tensor(voxel_size, dtype=dtype, device=dev)
    offset = torch.tensor([v / 2 + m for v, m in zip(voxel_size, range_min)], dtype=dtype, device=dev)
    return coords_bzyx[:, [3, 2, 1]].to(dtype) * vs + offset


def scatter_max(values: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    """(S, C) max of each segment's rows (every segment has a row here)."""
    out = values.new_zeros((num_segments, values.shape[1]))
    return out.scatter_reduce(0, index[:, None].expand_as(values), values, "amax", include_self=False)


class VFELayer(nn.Module):
    """Linear (no bias) → BN → ReLU (reference ``DynamicVFELayer``: ``linear``, ``norm``)."""

    def __init__(self, channels_in: int, channels_out: int):
        super().__init__()
        self.norm = FixedOrderBatchNorm1d(channels_out, eps=1e-3, momentum=0.01)
        self.linear = nn.Linear(channels_in, channels_out, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.norm(self.linear(x)))


class DynamicScatterVFE(nn.Module):
    """One frame's (V, 32) features over the union voxel set; rows of voxels without its points are 0."""

    def __init__(self, voxel_size, point_cloud_range):
        super().__init__()
        self.voxel_size = tuple(voxel_size)
        self.range_min = tuple(point_cloud_range[:3])
        widths = (9,) + VFE_CHANNELS
        # Layers after the first read [point feature | voxel max]: twice the previous width.
        self.vfe_layers = nn.ModuleList(
            VFELayer(widths[i] * (2 if i else 1), widths[i + 1]) for i in range(len(VFE_CHANNELS)))

    def decorate(self, frame: FrameVoxels, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(M, 9) inputs of the frame's points after one dummy point per empty union voxel (dummies first,
        voxel order, as the reference), the (M,) voxel of each, and the empty voxels."""
        V = coords.shape[0]
        occupied = torch.zeros(V, dtype=torch.bool, device=coords.device)
        occupied[frame.voxel] = True
        empty = torch.nonzero(~occupied).squeeze(1)
        centres = voxel_centres(coords, self.voxel_size, self.range_min, frame.points.dtype)
        pts = torch.cat([centres.index_select(0, empty), frame.points])
        voxel = torch.cat([empty, frame.voxel])
        counts = torch.bincount(voxel, minlength=V).clamp_(min=1).to(pts.dtype)
        mean = pts.new_zeros((V, 3)).index_add_(0, voxel, pts) / counts[:, None]
        return torch.cat([pts, pts - mean[voxel], pts - centres[voxel]], dim=1), voxel, empty

    def forward(self, frame: FrameVoxels, coords: torch.Tensor) -> torch.Tensor:
        x, voxel, empty = self.decorate(frame, coords)
        V = coords.shape[0]
        for i, layer in enumerate(self.vfe_layers):
            point_feats = layer(x)
            voxel_feats = scatter_max(point_feats, voxel, V)
            if i < len(self.vfe_layers) - 1:
                x = torch.cat([point_feats, voxel_feats[voxel]], dim=1)
        return voxel_feats.index_fill(0, empty, 0.0)
