"""ΔFlow (Zhang et al., "DeltaFlow: An Efficient Multi-frame Scene Flow Estimation Method", NeurIPS 2025).

Frames P_{t−N} … P_t are moved into the ego frame of P_t (each directly as inv(pose_t)·pose_{t−n};
float64, or the reference's float32 arithmetic with ``ego_precision: reference``); every frame is voxelized and gets per-point and per-voxel features; the Δ
scheme (deltaflow/ops/delta.py) folds all frames into one sparse tensor of constant feature size; a
sparse MinkUNet processes it; each point of P_{t−1} gathers its voxel's output and a point decoder
predicts the residual flow. Ground points, points outside the grid and non-finite points get ego flow.
"""
from __future__ import annotations

from typing import ClassVar, Literal

import torch
from pydantic import Field, model_validator

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.blocks.decoders import GRUDecoder, MLPDecoder
from deltaflow.models.blocks.minkunet import MinkUNet
from deltaflow.models.blocks.residual_flow import PointVoxelEncoder
from deltaflow.models.config import GridConfig
from deltaflow.models.registry import register
from deltaflow.ops.delta import sparse_delta
from deltaflow.ops.sparse_tensor import SparseTensor
from deltaflow.ops.voxelize import coords_from_keys, features_at_points

# Each of the 4 stride-2 levels halves the grid: every dimension must stay an integer.
UNET_DOWNSAMPLE = 16


class DeltaFlowConfig(GridConfig):
    """ΔFlow (SPEC §2). Defaults = the reference's 'local' configuration."""

    name: Literal["deltaflow"] = "deltaflow"
    default_num_frames: ClassVar[int] = 5   # frames including P_t; N = num_frames − 1 history deltas
    decay_factor: float = Field(0.4, description="λ of Eq. 3")
    planes: tuple[int, ...] = (16, 32, 64, 128, 256, 256, 128, 64, 32, 16)
    num_layer: tuple[int, ...] = (2, 2, 2, 2, 2, 2, 2, 2, 2)
    decoder: Literal["mlp", "gru"] = "mlp"
    point_feature_dim: int = 16
    allow_indivisible_grid: bool = Field(
        False,
        description=(
            "accept grid axes not divisible by 16, as the reference does for its AV2 leaderboard grid "
            "512×512×40: at a level whose size is odd, the stride-2 conv has no output for the last "
            "slab of sites, which then get zero features back from the inverse conv (spconv's behaviour, "
            "reproduced exactly so published weights give the published outputs)"
        ),
    )

    @model_validator(mode="after")
    def _check_model(self):
        if len(self.planes) != 10:
            raise ValueError(f"planes must have 10 entries (input, 4 down, 4 up + output), got {len(self.planes)}")
        if len(self.num_layer) != 9:
            raise ValueError(f"num_layer must have 9 entries (4 down, 4 up stages + input), got {len(self.num_layer)}")
        if self.planes[-1] != self.point_feature_dim:
            raise ValueError(
                f"planes[-1] ({self.planes[-1]}) must equal point_feature_dim ({self.point_feature_dim}): "
                f"the decoder concatenates both"
            )
        for axis, n in zip("xyz", self.grid_size):
            if n % UNET_DOWNSAMPLE and not self.allow_indivisible_grid:
                raise ValueError(
                    f"grid size on {axis} is {n}, not divisible by {UNET_DOWNSAMPLE}: the 4-level sparse U-Net "
                    f"halves each axis 4 times and its inverse convs must land on the same voxels. "
                    f"Choose point_cloud_range/voxel_size so that every axis has a multiple of 16 cells, or set "
                    f"allow_indivisible_grid: true to reproduce the reference (which then drops the last "
                    f"slab at deep levels)"
                )
        return self


class DeltaFlow(SceneFlowModel):
    def __init__(self, config: DeltaFlowConfig | None = None):
        super().__init__()
        self.config = config or DeltaFlowConfig()
        c = self.config
        self.pc2voxel = PointVoxelEncoder(c.voxel_size, c.point_cloud_range, c.grid_size, c.point_feature_dim)
        self.backbone = MinkUNet(c.planes, c.num_layer)
        decoder_cls = MLPDecoder if c.decoder == "mlp" else GRUDecoder
        self.flowdecoder = decoder_cls(voxel_dim=c.planes[-1], point_dim=c.point_feature_dim)

    def forward(self, frames: Frames) -> FlowPrediction:
        c = self.config
        ego = self.ego_compensation(frames)
        grid = c.grid_size
        keys, vfeats = [], []
        for f, (vox, rows, pfeat, vfeat) in enumerate(self.pc2voxel.encode_frames(ego.points, frames)):
            keys.append(vox.voxel_keys)
            vfeats.append(vfeat)
            if f == c.num_frames - 2:
                vox0, rows0, pfeat0 = vox, rows, pfeat
        union_keys, delta_feats = sparse_delta(keys, vfeats, c.decay_factor)
        if not (union_keys.numel() and rows0.numel()):
            return ego.prediction(None, None, union_keys.numel())
        x = SparseTensor(delta_feats, coords_from_keys(union_keys, grid), grid, frames.batch_size)
        y = self.backbone(x)
        out_keys = y.keys
        v2p = features_at_points(out_keys, y.features, vox0)  # the union holds every frame's voxels
        extras = {"delta_keys": union_keys, "delta_features": delta_feats,
                  "point_features": pfeat0, "point_rows": rows0,  # features of P_{t−1}'s rows, voxel by voxel
                  "backbone_keys": out_keys, "backbone_features": y.features,
                  # (pairs, C_in, C_out) of every backbone conv, for FLOP accounting
                  "conv_pairs": torch.tensor(x.cache.pair_log, dtype=torch.int64)}
        return ego.prediction(rows0, self.flowdecoder(v2p, pfeat0), union_keys.numel(), extras)


register(DeltaFlowConfig, DeltaFlow)
