"""SSF (Khoche et al., "SSF: Sparse Long-Range Scene Flow for Autonomous Driving", ICRA 2025; OpenSceneFlow ``SSF``).

Two frames, P_t−1 moved into the ego frame of P_t, are voxelised together on 0.2 m pillars; the union of
their occupied voxels is the only sparse set (no dense pseudo-image, hence long range at little cost).
Each frame is encoded over every union voxel by the dynamic scatter VFE (deltaflow/models/blocks/scatter_vfe.py,
32 channels per frame), the sparse U-Net (deltaflow/models/blocks/sparse_unet.py) maps the [P_t−1 | P_t]
features (64) to 128 channels on the same voxels, and a linear head predicts each point's residual from
[its voxel's VFE features (64), U-Net output (128), Linear(3→64) of an offset]:
Linear(256→32) → GELU → Linear(32→3). Reference: 38,842,019 parameters, 252 state-dict entries.

Reproduced for the reference's weights: the head's offset is not the point's own. The reference indexes the
frame's per-point offsets with the *voxel* index, so the r-th point of P_t−1 gets the offset of the point
whose row (among the frame's points the network sees) is its voxel's row in the union set, zero where
there are more voxels than points (``head_offsets``). Ground, out-of-range and non-finite points get ego flow.
"""
from __future__ import annotations

from typing import ClassVar, Literal

import torch
from torch import nn

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.blocks.scatter_vfe import DynamicScatterVFE, union_voxels
from deltaflow.models.blocks.sparse_unet import SimpleSparseUNet
from deltaflow.models.config import GridConfig
from deltaflow.models.registry import register
from deltaflow.ops.sparse_tensor import SparseTensor


class SSFConfig(GridConfig):
    """Defaults = the reference's (``conf/model/ssf.yaml`` with ``conf/config.yaml``'s range): 0.2 m pillars,
    x, y ±51.2 m, z [−3, 3] m in one cell → grid 512×512×1."""

    name: Literal["ssf"] = "ssf"
    exact_num_frames: ClassVar[int | None] = 2
    min_cells: ClassVar[tuple[int, int, int]] = (2, 2, 1)   # one z cell: pillars

    voxel_size: tuple[float, float, float] = (0.2, 0.2, 6.0)
    point_cloud_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)


class SimpleLinearDecoder(nn.Module):
    """Reference ``SimpleLinearDecoder(64)`` (names as its ``head``)."""

    def __init__(self, channels: int = 64):
        super().__init__()
        self.offset_encoder = nn.Linear(3, channels)
        self.decoder = nn.Sequential(nn.Linear(4 * channels, 32), nn.GELU(), nn.Linear(32, 3))

    def forward(self, before: torch.Tensor, after: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([before, after, self.offset_encoder(offsets)], dim=1))


def point_offsets(points: torch.Tensor, coords_bzyx: torch.Tensor, voxel_size, range_min) -> torch.Tensor:
    """(K, 3) each point minus its voxel's centre, in the reference voxeliser's arithmetic
    (c·v + min + v/2, float32)."""
    vs = torch.tensor(voxel_size, dtype=points.dtype, device=points.device)
    lo = torch.tensor(range_min, dtype=points.dtype, device=points.device)
    return points - (coords_bzyx[:, [3, 2, 1]].to(points.dtype) * vs + lo + vs / 2)


def head_offsets(own: torch.Tensor, voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """The offsets the reference's head receives: row ``voxel[r]`` of the points' own offsets ``own``
    (zero-padded to ``num_voxels`` rows when there are fewer points than voxels), for every point r."""
    if num_voxels > own.shape[0]:
        own = torch.cat([own, own.new_zeros((num_voxels - own.shape[0], 3))])
    return own.index_select(0, voxel)


class SSF(SceneFlowModel):
    def __init__(self, config: SSFConfig | None = None):
        super().__init__()
        self.config = config or SSFConfig()
        c = self.config
        self.voxel_encoder = DynamicScatterVFE(c.voxel_size, c.point_cloud_range)
        self.backbone = SimpleSparseUNet(in_channels=64, base_channels=64)
        self.head = SimpleLinearDecoder(64)

    def forward(self, frames: Frames) -> FlowPrediction:
        c = self.config
        ego = self.ego_compensation(frames)
        several = frames.batch_size > 1
        union = union_voxels(ego.points, [frames.batch_index(f) if several else None for f in range(2)],
                             [None if frames.ground_mask is None else g for g in frames.ground_mask],
                             c.voxel_size, c.point_cloud_range, c.grid_size)
        pc0 = union.frames[0]
        V = union.num_voxels
        if not pc0.rows.numel():
            return ego.prediction(None, None, V)
        # [P_t−1 VFE | P_t VFE]: the backbone's input and the head's "before" features
        vfe = torch.cat([self.voxel_encoder(f, union.coords) for f in union.frames], dim=1)
        after = self.backbone(SparseTensor(vfe, union.coords, union.spatial_shape, frames.batch_size)).features
        offsets = head_offsets(point_offsets(pc0.points, union.coords.index_select(0, pc0.voxel), c.voxel_size,
                                             c.point_cloud_range[:3]), pc0.voxel, V)
        residual = self.head(vfe.index_select(0, pc0.voxel), after.index_select(0, pc0.voxel), offsets)
        extras = {"voxel_coors_bzyx": union.coords, "vfe_features": vfe, "backbone_out_features": after,
                  "decoder_point_offsets": offsets, "point_rows": pc0.rows}
        # num_delta_voxels: the union voxels, SSF's active set
        return ego.prediction(pc0.rows, residual, V, extras)


register(SSFConfig, SSF)
