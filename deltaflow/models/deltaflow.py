"""ΔFlow (Zhang et al., "DeltaFlow: An Efficient Multi-frame Scene Flow Estimation Method", NeurIPS 2025).

Frames P_{t−N} … P_t are moved into the ego frame of P_t (float64 transforms, each directly as
inv(pose_t)·pose_{t−n}); every frame is voxelized and gets per-point and per-voxel features; the Δ
scheme (deltaflow/ops/delta.py) folds all frames into one sparse tensor of constant feature size; a
sparse MinkUNet processes it; each point of P_{t−1} gathers its voxel's output and a point decoder
predicts the residual flow. Ground points, points outside the grid and non-finite points get ego flow.
"""
from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.config import DeltaFlowConfig
from deltaflow.models.decoders import GRUDecoder, MLPDecoder
from deltaflow.models.minkunet import MinkUNet
from deltaflow.models.registry import register
from deltaflow.ops.delta import sparse_delta
from deltaflow.ops.point_features import PointFeatureNet
from deltaflow.ops.sparse_tensor import SparseTensor
from deltaflow.ops.voxelize import coords_from_keys, features_at_points, voxelize


def transform_by_sample(points: torch.Tensor, offsets: torch.Tensor, T: torch.Tensor,
                        displacement: bool = False) -> torch.Tensor:
    """Apply T[b] (B, 4, 4) float64 to the rows of sample b (``T·p``, or ``T·p − p`` with
    ``displacement``); float64 arithmetic, float32 result."""
    out = torch.empty_like(points, dtype=torch.float32)
    bounds = offsets.tolist()
    for b in range(len(bounds) - 1):  # one GEMM per sample, no per-point matrices
        lo, hi = bounds[b], bounds[b + 1]
        if hi > lo:
            p = points[lo:hi].to(torch.float64)
            q = torch.matmul(p, T[b, :3, :3].T).add_(T[b, :3, 3])  # same bits as addmm, twice as fast on CPU
            out[lo:hi] = q.sub_(p) if displacement else q
    return out


def frames_in_latest_ego(frames: Frames) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Every frame's points in the ego frame of P_t (float32 out, float64 arithmetic) and, per sample,
    ``ego_t_SE3_ego_f`` (B, F, 4, 4) float64. P_t itself is used as given (as the reference does), not
    moved by inv(pose_t)·pose_t, which is the identity only up to rounding."""
    poses = frames.poses.to(torch.float64)
    rel = torch.linalg.inv(poses[:, -1])[:, None] @ poses    # (B, F, 4, 4): direct, not chained
    rel[:, -1] = torch.eye(4, dtype=torch.float64, device=rel.device)
    moved = [transform_by_sample(pts, frames.offsets[f], rel[:, f]) for f, pts in enumerate(frames.points[:-1])]
    return moved + [frames.points[-1].to(torch.float32)], rel


class PointVoxelEncoder(nn.Module):
    """Voxelize one frame of a batch and compute point + voxel features (reference ``pc2voxel``)."""

    def __init__(self, config):
        super().__init__()
        self.voxel_size = tuple(config.voxel_size)
        self.point_cloud_range = tuple(config.point_cloud_range)
        self.grid_size = config.grid_size
        self.feature_net = PointFeatureNet(config.point_feature_dim)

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


class DeltaFlow(SceneFlowModel):
    def __init__(self, config: DeltaFlowConfig | None = None):
        super().__init__()
        self.config = config or DeltaFlowConfig()
        c = self.config
        self.pc2voxel = PointVoxelEncoder(c)
        self.backbone = MinkUNet(c.planes, c.num_layer)
        decoder_cls = MLPDecoder if c.decoder == "mlp" else GRUDecoder
        self.flowdecoder = decoder_cls(voxel_dim=c.planes[-1], point_dim=c.point_feature_dim)

    def forward(self, frames: Frames) -> FlowPrediction:
        c = self.config
        if frames.num_frames != c.num_frames:
            raise ValueError(f"batch has {frames.num_frames} frames, model expects num_frames={c.num_frames}")
        moved, rel = frames_in_latest_ego(frames)
        B = frames.batch_size
        grid = c.grid_size
        keys, vfeats = [], []
        for f, (vox, rows, pfeat, vfeat) in enumerate(self.pc2voxel.encode_frames(moved, frames)):
            keys.append(vox.voxel_keys)
            vfeats.append(vfeat)
            if f == c.num_frames - 2:
                vox0, rows0, pfeat0 = vox, rows, pfeat
        union_keys, delta_feats = sparse_delta(keys, vfeats, c.decay_factor)

        pts0 = frames.points[-2]
        flow_ego = transform_by_sample(pts0, frames.offsets[-2], rel[:, -2], displacement=True)
        residual = torch.zeros_like(flow_ego)
        in_range = torch.zeros(len(pts0), dtype=torch.bool, device=pts0.device)
        extras: dict[str, torch.Tensor] = {}
        if union_keys.numel() and rows0.numel():
            x = SparseTensor(delta_feats, coords_from_keys(union_keys, grid), grid, B)
            y = self.backbone(x)
            out_keys = y.keys
            v2p = features_at_points(out_keys, y.features, vox0)  # the union holds every frame's voxels
            residual = residual.index_put((rows0,), self.flowdecoder(v2p, pfeat0))
            in_range[rows0] = True
            extras = {"delta_keys": union_keys, "delta_features": delta_feats,
                      "point_features": pfeat0, "point_rows": rows0,  # features of P_{t−1}'s rows, voxel by voxel
                      "backbone_keys": out_keys, "backbone_features": y.features,
                      # (pairs, C_in, C_out) of every backbone conv, for FLOP accounting
                      "conv_pairs": torch.tensor(x.cache.pair_log, dtype=torch.int64)}
        self.last_num_delta_voxels = int(union_keys.numel())
        return FlowPrediction(
            flow_total=flow_ego + residual,
            flow_ego=flow_ego,
            flow_residual=residual,
            offsets=frames.offsets[-2],
            in_range=in_range,
            num_delta_voxels=int(union_keys.numel()),
            extras=extras,
        )


register("deltaflow", DeltaFlowConfig, DeltaFlow)
