"""Pillar models (FastFlow3D, DeFlow: two frames; DeFlow++: three): shared config, pillar encoder and forward.

Every frame is moved into the ego frame of P_t (deltaflow/models/blocks/residual_flow.py, as for ΔFlow);
each frame is voxelized with one voxel spanning the whole z range (a pillar) by the shared voxelizer and point-feature net
(reference ``embedder``: Linear(9→32) → BN → ReLU, pillar feature = mean). Pillar features are
scattered into the B×C×H×W pseudo-image these methods define (H = y cells, W = x cells, the
reference's layout) — the only dense tensor — and the shared-weight 2D U-Net processes them all. Each
point of P_{t−1} gathers, at its own pillar only, [its pseudo-image column of every frame, oldest first
(32 per frame), the U-Net output (32 per frame)] and its offset from the pillar centre (3); a head
predicts the residual flow.
"""
from __future__ import annotations

from typing import ClassVar

import torch
from pydantic import model_validator
from torch import nn

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.blocks.residual_flow import PointVoxelEncoder
from deltaflow.models.blocks.unet2d import UNET2D_DOWNSAMPLE, FastFlow3DUNet
from deltaflow.models.config import GridConfig

PILLAR_CHANNELS = 32      # reference DynamicEmbedder(feat_channels=32); the U-Net expects 32


class PillarConfig(GridConfig):
    """Grid of a pillar model: defaults = the reference's (0.2 m pillars, ±51.2 m, z [−3, 3] in one cell)."""

    min_cells: ClassVar[tuple[int, int, int]] = (2, 2, 1)   # one z cell: the pillar
    exact_num_frames: ClassVar[int | None] = 2

    voxel_size: tuple[float, float, float] = (0.2, 0.2, 6.0)
    point_cloud_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)

    @model_validator(mode="after")
    def _check_pillars(self):
        name = self.name
        nx, ny, nz = self.grid_size
        if nz != 1:
            raise ValueError(f"{name} uses pillars: voxel_size z must span the z range (one cell), got {nz} "
                             f"cells; set voxel_size[2] = point_cloud_range[5] − point_cloud_range[2]")
        for axis, n in (("x", nx), ("y", ny)):
            if n % UNET2D_DOWNSAMPLE:
                raise ValueError(f"pseudo-image size on {axis} is {n}, not divisible by {UNET2D_DOWNSAMPLE}: the "
                                 f"2D U-Net halves it 3 times and upsamples ×2 back onto the skip connections")
        return self


class PillarEncoder(PointVoxelEncoder):
    """Shared voxelize + decoration + PFN with 32 channels (reference ``embedder.feature_net``), and
    the scatter of pillar features into the pseudo-image."""

    def __init__(self, config: PillarConfig):
        super().__init__(config.voxel_size, config.point_cloud_range, config.grid_size, PILLAR_CHANNELS)

    def pseudo_image(self, voxel_coords: torch.Tensor, voxel_feats: torch.Tensor, batch_size: int) -> torch.Tensor:
        """(B, C, H=ny, W=nx) canvas, zeros where no pillar; ``voxel_coords`` rows are [b, x, y, 0]."""
        nx, ny, _ = self.grid_size
        canvas = voxel_feats.new_zeros(batch_size * ny * nx, voxel_feats.shape[1])
        canvas[(voxel_coords[:, 0] * ny + voxel_coords[:, 2]) * nx + voxel_coords[:, 1]] = voxel_feats
        return canvas.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2)


def gather_pillars(image: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """(K, C) rows of a (B, C, H, W) image at integer [b, x, y, …] coordinates (a sparse gather)."""
    return image[coords[:, 0], :, coords[:, 2], coords[:, 1]]


class PillarModel(SceneFlowModel):
    """Forward pass shared by FastFlow3D, DeFlow and DeFlow++; subclasses set ``self.head`` (a point decoder
    taking ([before (32 per frame), after (32 per frame)] per point, offset (3)) → residual (3))."""

    head: nn.Module

    def __init__(self, config: PillarConfig):
        super().__init__()
        self.config = config
        self.embedder = PillarEncoder(config)
        self.backbone = FastFlow3DUNet(config.num_frames)

    def forward(self, frames: Frames) -> FlowPrediction:
        ego = self.ego_compensation(frames)
        moved = ego.points
        B, n = frames.batch_size, len(moved)
        images, pc0 = [], None
        for f in range(n):   # oldest first, P_t last, all in the ego frame of P_t; same encoder weights
            exclude = None if frames.ground_mask is None else frames.ground_mask[f]
            vox, rows, pfeat, vfeat = self.embedder(moved[f], frames.batch_index(f), exclude)
            images.append(self.embedder.pseudo_image(vox.voxel_coords, vfeat, B))
            if f == n - 2:   # P_t−1: the frame whose flow is predicted
                pc0 = (vox, rows, moved[f][rows])
        vox0, rows0, points0 = pc0
        if not rows0.numel():
            return ego.prediction(None, None, vox0.num_voxels)
        after = self.backbone(*images)
        at = vox0.point_coords
        before = torch.cat([gather_pillars(image, at) for image in images], dim=1)
        offsets = points0 - self.pillar_centres(at, points0.dtype)
        residual = self.head(before, gather_pillars(after, at), offsets)
        # num_delta_voxels: the occupied pillars of P_t−1
        return ego.prediction(rows0, residual, vox0.num_voxels)

    def pillar_centres(self, coords: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """Centre (K, 3) of the pillar of each [b, x, y, z] row, as the reference computes it."""
        vs = torch.tensor(self.config.voxel_size, dtype=dtype, device=coords.device)
        lo = torch.tensor(self.config.point_cloud_range[:3], dtype=dtype, device=coords.device)
        return coords[:, 1:4].to(dtype) * vs + lo + vs / 2
