"""Per-point decoration and the point feature net (SPEC §2.2–2.3).

Each point gets 9 values ``[x, y, z, p − mean(voxel points), p − voxel centre]`` → Linear(9→16, no
bias) → BatchNorm1d(eps 1e-3, momentum 0.01) → ReLU; the voxel feature is the mean over its points.
Module names match the reference checkpoints (``feature_net.pfn_layers.0.{0,1}``).

In eval mode the net runs folded: with BatchNorm's running statistics folded into the Linear weights
A = [A₁ A₂ A₃] (one 16×3 block per decoration group), the pre-activation of point p in voxel v is
(A₁+A₂+A₃)·p − A₂·mean_v − A₃·centre_v + shift: one product of [p, mean_v, centre_v] with the
folded weights, bias included, and an in-place ReLU. No differences p − mean, p − centre are formed
and BatchNorm is not a pass of its own, which roughly halves the per-frame encoder time (it runs
once per frame, so it sets how runtime grows with num_frames).
"""
from __future__ import annotations

import torch
from torch import nn

from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d
from deltaflow.ops.voxelize import VoxelAssignment


def voxel_centres(vox: VoxelAssignment, voxel_size, range_min, dtype: torch.dtype) -> torch.Tensor:
    """(V, 3) centre of each voxel as the reference computes it: c·v + (v/2 + min), the offset folded
    in double, then cast to ``dtype``."""
    dev = vox.voxel_cells.device
    vs = torch.tensor(voxel_size, dtype=dtype, device=dev)
    offset = torch.tensor([v / 2 + m for v, m in zip(voxel_size, range_min)], dtype=dtype, device=dev)
    return vox.voxel_cells[:, :3].to(dtype) * vs + offset  # not in place: .to may return the cells themselves


def decorate_points(points: torch.Tensor, vox: VoxelAssignment, voxel_size, range_min) -> torch.Tensor:
    """(K, 9) decoration of the kept points, given in ``vox.kept_rows`` order."""
    mean = vox.segments.mean(points)
    f_cluster = points - mean[vox.point_to_voxel]
    centre = voxel_centres(vox, voxel_size, range_min, points.dtype)[vox.point_to_voxel]
    return torch.cat([points, f_cluster, points - centre], dim=1)


class PointFeatureNet(nn.Module):
    """Decorated points → 16-d point features; voxel features = their mean."""

    def __init__(self, out_channels: int = 16, in_channels: int = 9):
        super().__init__()
        self.pfn_layers = nn.ModuleList([
            nn.Sequential(
                nn.Linear(in_channels, out_channels, bias=False),
                FixedOrderBatchNorm1d(out_channels, eps=1e-3, momentum=0.01),
                nn.ReLU(inplace=True),
            )
        ])

    def forward(self, decorated: torch.Tensor, vox: VoxelAssignment) -> tuple[torch.Tensor, torch.Tensor]:
        point_feats = self.pfn_layers[0](decorated)
        voxel_feats = vox.segments.mean(point_feats)
        return point_feats, voxel_feats

    def folded_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(9, C) weights with BatchNorm's running statistics folded in, and the (C,) shift."""
        linear, bn = self.pfn_layers[0][0], self.pfn_layers[0][1]
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        return (linear.weight * scale[:, None]).T, bn.bias - bn.running_mean * scale

    def folded_encoder(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(9, C) weights acting on [p, mean_v, centre_v] (``encode``'s form of the folded net) and the
        (C,) shift; computed once per forward pass and passed to every frame's ``encode``."""
        a, shift = self.folded_weights()
        a_point, a_mean, a_centre = a[0:3], a[3:6], a[6:9]
        return torch.cat([a_point + a_mean + a_centre, -a_mean, -a_centre]).contiguous(), shift

    def encode(self, points: torch.Tensor, vox: VoxelAssignment, voxel_size, range_min,
               folded: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Point and voxel features of the kept points (in ``vox.kept_rows`` order):
        ``forward(decorate_points(…))``, folded in eval mode (``folded``: ``folded_encoder()``)."""
        if self.training:  # BatchNorm uses batch statistics: no folding
            return self(decorate_points(points, vox, voxel_size, range_min), vox)
        weights, shift = folded if folded is not None else self.folded_encoder()
        mean = vox.segments.mean(points)
        centre = voxel_centres(vox, voxel_size, range_min, points.dtype)
        voxel_terms = torch.cat([mean, centre], dim=1).index_select(0, vox.point_to_voxel)  # of each point's voxel
        point_feats = torch.addmm(shift, torch.cat([points, voxel_terms], dim=1), weights).relu_()
        voxel_feats = vox.segments.mean(point_feats)
        return point_feats, voxel_feats
