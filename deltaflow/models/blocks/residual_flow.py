"""What every residual-flow model shares: ego compensation, the point/voxel encoder and the forward tail.

These models (ΔFlow, Flow4D, DeFlow, FastFlow3D, NSFP, ego-motion flow) predict F = F_ego + ΔF for the
points of P_{t−1}: every frame is first moved into the ego frame of P_t (``EgoCompensation``, made by
``SceneFlowModel.ego_compensation`` at the config's ``ego_precision``), a network predicts the residual ΔF
of the points it sees, and ``EgoCompensation.prediction`` adds the ego flow and gives every other point
(ground, outside the grid, non-finite) ego flow only (deltaflow/geometry.py).
"""
from __future__ import annotations

from collections.abc import Iterator
from functools import cached_property

import torch
from torch import nn

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.geometry import EgoPrecision, relative_poses, transform_by_sample
from deltaflow.ops.point_features import PointFeatureNet
from deltaflow.ops.voxelize import voxelize


class EgoCompensation:
    """A batch's frames in the ego frame of P_t, at the model config's ``ego_precision`` (given once, here):
    ``rel`` (B, F, 4, 4) float64 ``ego_t_SE3_ego_f`` per sample, ``points`` every frame's points moved
    (float32), and ``prediction`` the forward tail that adds the ego flow to a network's residual."""

    def __init__(self, frames: Frames, precision: EgoPrecision):
        self.frames = frames
        self.precision = precision
        self.rel = relative_poses(frames.poses, precision)

    @cached_property
    def points(self) -> list[torch.Tensor]:
        """Every frame's points in the ego frame of P_t (float32). P_t itself is used as given (as the
        reference does), not moved by inv(pose_t)·pose_t, which is the identity only up to rounding."""
        frames = self.frames
        moved = [transform_by_sample(pts, frames.offsets[f], self.rel[:, f], precision=self.precision)
                 for f, pts in enumerate(frames.points[:-1])]
        return moved + [frames.points[-1].to(torch.float32)]

    def prediction(self, rows: torch.Tensor | None, residual: torch.Tensor | None, num_active: int,
                   extras: dict[str, torch.Tensor] | None = None) -> FlowPrediction:
        """The forward tail: ego flow of every point of P_{t−1} plus the network's ``residual`` (K, 3) at its
        ``rows`` (K,) of P_{t−1} (None or empty: the network saw no point); ``num_active`` the active sites
        reported as ``num_delta_voxels``."""
        frames = self.frames
        pts = frames.points[-2]
        flow_ego = transform_by_sample(pts, frames.offsets[-2], self.rel[:, -2], displacement=True,
                                       precision=self.precision)
        full = torch.zeros_like(flow_ego)
        in_range = torch.zeros(len(pts), dtype=torch.bool, device=pts.device)
        if rows is not None and rows.numel():
            full = full.index_put((rows,), residual.to(full.dtype))
            in_range[rows] = True
        return FlowPrediction(
            flow_total=flow_ego + full,
            flow_ego=flow_ego,
            flow_residual=full,
            offsets=frames.offsets[-2],
            in_range=in_range,
            num_delta_voxels=int(num_active),
            extras=extras or {},
        )


class PointVoxelEncoder(nn.Module):
    """Voxelize one frame of a batch and compute point + voxel features (reference ``pc2voxel``)."""

    def __init__(self, voxel_size, point_cloud_range, grid_size, feature_dim: int):
        super().__init__()
        self.voxel_size = tuple(voxel_size)
        self.point_cloud_range = tuple(point_cloud_range)
        self.grid_size = tuple(grid_size)
        self.feature_net = PointFeatureNet(feature_dim)

    def forward(self, points: torch.Tensor, batch_index: torch.Tensor | None, exclude: torch.Tensor | None,
                folded: tuple[torch.Tensor, torch.Tensor] | None = None):
        """One frame; ``batch_index`` (N,) the sample of each point (None: a single sample)."""
        if exclude is not None and bool(exclude.any()):
            idx = torch.nonzero(~exclude).squeeze(1)
            points = points.index_select(0, idx)
            batch_index = None if batch_index is None else batch_index.index_select(0, idx)
        else:
            idx = None
        vox = voxelize(points, batch_index, self.voxel_size, self.point_cloud_range, self.grid_size)
        kept_rows = vox.kept_rows if idx is None else idx[vox.kept_rows]
        point_feats, voxel_feats = self.feature_net.encode(points.index_select(0, vox.kept_rows), vox,
                                                           self.voxel_size, self.point_cloud_range[:3], folded)
        return vox, kept_rows, point_feats, voxel_feats

    def encode_frames(self, moved: list[torch.Tensor], frames: Frames) -> Iterator[tuple]:
        """``forward`` of each frame (oldest → newest) of ``frames``, whose points ``moved`` are already
        in the ego frame of P_t; each frame's ground mask, if any, excludes its points. A generator, so
        a caller keeps only what it needs of each frame (not every frame's point features)."""
        folded = None if self.training else self.feature_net.folded_encoder()  # once, not per frame
        for f, pts in enumerate(moved):
            exclude = None if frames.ground_mask is None else frames.ground_mask[f]
            yield self(pts, frames.batch_index(f) if frames.batch_size > 1 else None, exclude, folded)
