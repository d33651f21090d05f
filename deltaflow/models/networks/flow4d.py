"""Flow4D (Kim et al., "Flow4D: Leveraging 4D Voxel Network for LiDAR Scene Flow Estimation", RA-L 2025).

The multi-frame design ΔFlow is compared with (SPEC §2): frames P_{t−N} … P_t are moved into the ego
frame of P_t (the same ego compensation and point encoder as ΔFlow); every frame's voxels are
stacked on a fourth, temporal sparse axis — time index 0 = the oldest frame … F−1 = P_t, in numeric
order (the reference sorts ``pch*`` keys as strings, which misorders ≥ 12 frames); the 4D backbone
(deltaflow/models/blocks/unet4d.py) runs on all F × V sites; the 3D slice of frame t−1 is taken out and
each P_{t−1} point gathers its voxel's feature; the MLP head predicts the residual flow. The cost grows
with frames × voxels, where ΔFlow's grows with the union of voxels only. Ground points, points outside
the grid and non-finite points get ego flow.
"""
from __future__ import annotations

from typing import ClassVar, Literal

import torch
from pydantic import Field, model_validator

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.blocks.decoders import MLPDecoder
from deltaflow.models.blocks.residual_flow import PointVoxelEncoder
from deltaflow.models.blocks.unet4d import Network4D
from deltaflow.models.config import GridConfig
from deltaflow.models.registry import register
from deltaflow.ops.sparse_tensor import SparseTensor
from deltaflow.ops.voxelize import features_at_points, linear_keys

# x, y are pooled 4 times and z 3 times (the last pooling is (2, 2, 1, 1)).
XY_DOWNSAMPLE, Z_DOWNSAMPLE = 16, 8


class Flow4DConfig(GridConfig):
    """Flow4D (SPEC §2). Defaults = the reference's published run: 0.2 m voxels, ±51.2 m, z ±3.2 m, 5 frames."""

    name: Literal["flow4d"] = "flow4d"
    default_num_frames: ClassVar[int] = 5   # frames including P_t, all stacked on the time axis
    model_size: int = Field(16, ge=1, description="channel unit of the 4D U-Net (reference Network_4D.model_size)")
    point_feature_dim: int = 16

    @model_validator(mode="after")
    def _check_model(self):
        x, y, z = self.grid_size
        for axis, n, div in (("x", x, XY_DOWNSAMPLE), ("y", y, XY_DOWNSAMPLE), ("z", z, Z_DOWNSAMPLE)):
            if n % div:
                raise ValueError(
                    f"grid size on {axis} is {n}, not divisible by {div}: Flow4D pools x and y 4 times and z 3 "
                    f"times by 2, and its inverse convs must land on the same voxels; choose point_cloud_range/"
                    f"voxel_size so that x, y have a multiple of 16 cells and z a multiple of 8"
                )
        return self


class Flow4D(SceneFlowModel):
    def __init__(self, config: Flow4DConfig | None = None):
        super().__init__()
        self.config = config or Flow4DConfig()
        c = self.config
        self.embedder_4D = PointVoxelEncoder(c.voxel_size, c.point_cloud_range, c.grid_size, c.point_feature_dim)
        self.network_4D = Network4D(c.point_feature_dim, c.point_feature_dim, c.model_size)
        self.pointhead_3D = MLPDecoder(voxel_dim=c.point_feature_dim, point_dim=c.point_feature_dim)

    def forward(self, frames: Frames) -> FlowPrediction:
        c = self.config
        F = c.num_frames
        ego = self.ego_compensation(frames)
        coords, feats = [], []
        for f, (vox, rows, pfeat, vfeat) in enumerate(self.embedder_4D.encode_frames(ego.points, frames)):
            # f is the time index: 0 = oldest … F − 1 = P_t
            t = torch.full((vox.num_voxels, 1), f, dtype=torch.int64, device=vfeat.device)
            coords.append(torch.cat([vox.voxel_coords, t], dim=1))
            feats.append(vfeat)
            if f == F - 2:
                vox0, rows0, pfeat0 = vox, rows, pfeat
        coords_4d = torch.cat(coords)
        # Flow4D's active set is every frame's voxels: F × V sites on the 4D grid (reported like ΔFlow's Δ voxels).
        num_sites = coords_4d.shape[0]
        extras: dict[str, torch.Tensor] = {"coords_4d": coords_4d}
        if not rows0.numel():
            return ego.prediction(None, None, num_sites, extras)
        grid = c.grid_size
        x = SparseTensor(torch.cat(feats), coords_4d, (*grid, F), frames.batch_size)
        y = self.network_4D(x)
        # The 3D slice of P_{t−1} (reference ``Seperate_to_3D``); rows matched by voxel key, not position.
        slice_rows = torch.nonzero(y.coords[:, -1] == F - 2).squeeze(1)
        v2p = features_at_points(linear_keys(y.coords[slice_rows, :-1], grid), y.features[slice_rows], vox0)
        extras.update({"point_features": pfeat0, "point_rows": rows0,
                       "backbone_coords": y.coords, "backbone_features": y.features,
                       # (pairs, C_in, C_out) of every backbone conv, for FLOP accounting
                       "conv_pairs": torch.tensor(x.cache.pair_log, dtype=torch.int64)})
        return ego.prediction(rows0, self.pointhead_3D(v2p, pfeat0), num_sites, extras)


register(Flow4DConfig, Flow4D)
