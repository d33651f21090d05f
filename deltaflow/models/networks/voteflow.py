"""VoteFlow (Lin, Wang, Nan, Kooij, Caesar, "VoteFlow: Enforcing Local Rigidity in Self-Supervised Scene Flow",
CVPR 2025; OpenSceneFlow ``src/models/voteflow.py``).

FastFlow3D's pillar encoder (32 channels per frame) and shared-weight 2D U-Net (deltaflow/models/blocks/pillars.py)
plus a translation vote: every occupied pillar of P_t−1 compares its pseudo-image column with those of the P_t
pillars within the motion range (cosine similarity), each similarity is a vote for the translation (Δy, Δx) in
cells between the two pillars, and a pillar pools the votes of its m nearest P_t−1 pillars (local rigidity:
neighbours move alike) into an h × w translation volume (deltaflow/ops/hough.py). A small conv net turns the
volume into 64 features. Per point of P_t−1, a linear decoder reads [volume features (64), both frames'
pseudo-image columns (64), U-Net output (64), Linear(3→128) of the point's offset from its pillar centre]:
Linear(320→128) → GELU → (Linear(128→128) → ReLU) × (decoder_layers − 1) → Linear(128→3), the residual flow.
Reference (conf/model/voteflow.yaml, decoder_layers 1): 6,892,755 parameters.

What a port must copy (each is why a line below is as it is):

- Pillar order. The vote's pillars are each frame's occupied (y, x) cells, per sample, sorted by y·W + x
  (``calculate_unq_voxels``: y-major; our voxeliser's order is x-major). The order decides which pillars a
  search keeps (below), so it is reproduced exactly.
- Search semantics (deltaflow/ops/cell_neighbours.py), on integer cells, squared distances exact:
  P_t candidates of a P_t−1 pillar = pytorch3d ``ball_query``: the *first* n = 128 P_t pillars in that order
  with d² < r² (strict), r = max(⌈2(1 + 5e−9)·frames / voxel⌉ over x, y) = 11 cells at 0.2 m (so |Δ| ≤ 10 and
  the volume's row and column 0 never get a vote), −1 padded;
  the m = 8 pooling neighbours = pytorch3d ``knn_points`` among the P_t−1 pillars (the pillar itself included,
  at d² = 0); which pillars tied at the 8th distance it keeps depends on its kernel: CUDA's ``MinK`` scan by
  default (``knn_ties``; the reference runs on CUDA only), or the CPU kernel's lowest rows; a sample of fewer
  than 8 pillars is padded with row 0 (pytorch3d's zeros, so pillar 0 votes again); ``use_ball_query``: the
  first m within ⌈2(1 + 5e−9) / voxel⌉ cells instead.
- Vote: bin (Δy + h/2, Δx + w/2) with h = 2⌈2(1 + 5e−9)·frames / voxel_y⌉ (22 at 0.2 m), rows = y; a
  similarity against a padded candidate is cos(x, 0) = 0. Cosine similarity as torch computes it
  (``F.cosine_similarity``, eps 1e-8, same broadcast shapes as the reference).
- Volume net: Conv(1→16, 3, s2, p1, bias) → BN2d → ReLU → Conv(16→16, 3, s2, p1) → BN2d → ReLU → flatten
  (C, y, x) → Linear(⌈h/4⌉·⌈w/4⌉·16 → 64) → ReLU. In training its BatchNorm sees every padded volume of the
  batch (zeros), as the reference's: B × max over samples of max(P_t−1 pillars, P_t pillars); in eval the
  padding changes nothing and is left out.
- Concatenation order: [volume (64), P_t−1 column (32), P_t column (32), U-Net (64)], then the offset code.
- Offsets: point − (c·v + min + v/2) in float32, c = (x, y, 0) (the voxeliser's ``point_offsets``).
- The grid must be square (the reference flattens (y, x) as y·grid_feature_size[0] + x) with equal x and
  y voxel sizes (it asserts it). The reference's ``nz`` bins are computed and never used.

Ground, out-of-range and non-finite points get ego flow. Extras carry the intermediates under the
reference's names (rows of a sample beyond its own pillar count are padding; per-point rows follow
``point_rows``, the P_t−1 rows the network saw, in our voxel-by-voxel order, not the reference's point order).
"""
from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import nn

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.blocks.pillars import PILLAR_CHANNELS, PillarConfig, PillarModel, gather_pillars
from deltaflow.models.registry import register
from deltaflow.ops.cell_neighbours import KnnTies, ball_query_cells, knn_cells
from deltaflow.ops.hough import hough_votes_pooled
from deltaflow.ops.voxelize import VoxelAssignment

MOTION_PER_FRAME_M = 2.0 + 1e-8      # the reference's vote range: 20 m/s at 10 Hz, +1e-8 against exact cells
VOLUME_CHANNELS = 64                 # reference output_channels: the volume code and the U-Net's 2 × 32
OFFSET_CHANNELS = 128
DECODER_WIDTH = 128
# Pillars per chunk where a stage is exact chunk by chunk (eval): bounds the (chunk, n, 32) and conv buffers.
_CHUNK = 4096


class VoteFlowConfig(PillarConfig):
    """Defaults = the reference's (OpenSceneFlow ``conf/model/voteflow.yaml`` on ``conf/config.yaml``'s grid:
    0.2 m pillars, ±51.2 m, z [−3, 3] m)."""

    name: Literal["voteflow"] = "voteflow"
    use_voting: bool = Field(True, description="the translation vote (reference using_voting); off: the U-Net "
                                               "and pseudo-image features only")
    src_neighbours: int = Field(8, ge=1, description="P_t−1 pillars whose votes a pillar pools (reference m)")
    dst_candidates: int = Field(128, ge=1, description="P_t pillars a P_t−1 pillar votes with, the first ones "
                                                       "in y-major order within the range (reference n)")
    use_ball_query: bool = Field(False, description="pooling neighbours: the first src_neighbours within 2 m "
                                                    "(ball query) instead of the nearest (reference "
                                                    "use_ball_query)")
    knn_ties: KnnTies = Field("cuda", description="which of pytorch3d's knn_points kernels picks the nearest "
                                                  "pooling neighbours among pillars tied at the last distance: "
                                                  "cuda (the reference's device: its vote op is CUDA-only) or "
                                                  "cpu (the lowest rows); about one pillar in ten differs")
    vote_range_frames: int = Field(1, ge=1, description="frames of motion (2 m each) the vote covers; sets the "
                                                        "volume size (reference nframes)")
    decoder_layers: int = Field(1, ge=1, description="hidden layers of the point decoder (reference decoder_layers)")
    vol_conv_hidden_dim: int = Field(16, ge=1, description="channels of the volume net (reference "
                                                           "vol_conv_hidden_dim)")

    @model_validator(mode="after")
    def _check_square(self):
        vx, vy, _ = self.voxel_size
        nx, ny, _ = self.grid_size
        if vx != vy:
            raise ValueError(f"voteflow needs equal x and y voxel sizes (the reference asserts it), got {vx} and {vy}")
        if nx != ny:
            raise ValueError(f"voteflow needs a square grid (the reference flattens (y, x) with one side's length), "
                             f"got {nx} × {ny} cells; make the x and y ranges equal")
        return self

    @property
    def vote_half_bins(self) -> tuple[int, int]:
        """(y, x) half-size of the translation volume in cells (reference ny, nx before doubling)."""
        vx, vy, _ = self.voxel_size
        f = self.vote_range_frames
        return math.ceil(MOTION_PER_FRAME_M * f / vy), math.ceil(MOTION_PER_FRAME_M * f / vx)

    @property
    def vote_bins(self) -> tuple[int, int]:
        """(h, w) of the translation volume: rows Δy, columns Δx, zero at (h/2, w/2)."""
        hy, hx = self.vote_half_bins
        return 2 * hy, 2 * hx

    @property
    def candidate_radius(self) -> int:
        """Ball radius (cells) of a pillar's P_t candidates (reference radius_dst)."""
        return max(self.vote_half_bins)

    @property
    def neighbour_radius(self) -> int:
        """Ball radius (cells) of the pooling neighbours with ``use_ball_query`` (reference radius_src: one
        frame's motion, whatever vote_range_frames)."""
        vx, vy, _ = self.voxel_size
        return math.ceil(max(MOTION_PER_FRAME_M / vx, MOTION_PER_FRAME_M / vy))


class ConvBNBlock(nn.Module):
    """Conv2d (3×3, bias) → BatchNorm2d → ReLU; names as the reference's."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=True)
        self.bn = nn.BatchNorm2d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class VolumeEncoder(nn.Module):
    """(B, L, 1, h, w) vote volumes → (B, L, out) (reference ``VolConvBN``)."""

    def __init__(self, h: int, w: int, hidden: int = 16, out: int = VOLUME_CHANNELS):
        super().__init__()
        self.conv1 = ConvBNBlock(1, hidden, stride=2)
        self.conv2 = ConvBNBlock(hidden, hidden, stride=2)
        self.linear = nn.Linear(math.ceil(h / 4) * math.ceil(w / 4) * hidden, out)

    def forward(self, vol: torch.Tensor) -> torch.Tensor:
        B, L, _, h, w = vol.shape
        flat = vol.reshape(B * L, 1, h, w)
        # eval: every volume on its own (BatchNorm uses running statistics), so chunks give the same numbers
        step = len(flat) if self.training or len(flat) <= _CHUNK else _CHUNK
        out = [F.relu(self.linear(self.conv2(self.conv1(flat[i:i + step])).flatten(1)))
               for i in range(0, len(flat), step)]
        return torch.cat(out).view(B, L, -1)


class VoteFlowDecoder(nn.Module):
    """Per point: [features, Linear(3→128)(offset)] → Linear → GELU → (Linear → ReLU) × (layers − 1) → Linear(→3)
    (reference ``VoteFlowLinearDecoder``; names ``offset_encoder``, ``decoder.{0, 2, …}``)."""

    def __init__(self, in_channels: int, layers: int = 1):
        super().__init__()
        self.offset_encoder = nn.Linear(3, OFFSET_CHANNELS)
        mlp: list[nn.Module] = [nn.Linear(in_channels + OFFSET_CHANNELS, DECODER_WIDTH), nn.GELU()]
        for _ in range(layers - 1):
            mlp += [nn.Linear(DECODER_WIDTH, DECODER_WIDTH), nn.ReLU()]
        mlp.append(nn.Linear(DECODER_WIDTH, 3))
        self.decoder = nn.Sequential(*mlp)

    def forward(self, feats: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([feats, self.offset_encoder(offsets)], dim=-1))


class PillarTable:
    """One frame's occupied pillars in the reference's order: per sample, sorted by y·W + x. ``cells`` (B, Lp, 2)
    (y, x) int64, −1 rows past a sample's ``counts``; ``point_sample`` / ``point_pillar`` each kept point's
    sample and pillar row there (``vox.kept_rows`` order)."""

    def __init__(self, vox: VoxelAssignment, batch_size: int, grid_xy: tuple[int, int], rows: int | None = None):
        nx, ny = grid_xy
        coords = vox.voxel_coords                                   # [b, x, y, 0], x-major
        order = torch.argsort((coords[:, 0] * ny + coords[:, 2]) * nx + coords[:, 1])
        rank = torch.empty_like(order)
        rank[order] = torch.arange(len(order), device=order.device)
        b = coords[order, 0]
        self.counts = torch.bincount(b, minlength=batch_size)
        starts = self.counts.cumsum(0) - self.counts
        local = torch.arange(len(order), device=order.device) - starts[b]
        self.rows = int(self.counts.max()) if rows is None else rows
        self.cells = torch.full((batch_size, self.rows, 2), -1, dtype=torch.int64, device=coords.device)
        self.cells[b, local] = coords[order][:, [2, 1]]
        self.point_sample = coords[vox.point_to_voxel, 0]
        self.point_pillar = (rank - starts[coords[:, 0]])[vox.point_to_voxel]

    def sample(self, b: int) -> torch.Tensor:
        return self.cells[b, :int(self.counts[b])]

    def columns(self, image: torch.Tensor) -> torch.Tensor:
        """(B, Lp, C) pseudo-image column at each pillar, 0 on padding rows."""
        B, C, H, W = image.shape
        ok = self.cells[..., 0] >= 0
        flat = (self.cells[..., 0] * W + self.cells[..., 1]).clamp(min=0)
        cols = image.reshape(B, C, H * W).transpose(1, 2)[torch.arange(B, device=image.device)[:, None], flat]
        return torch.where(ok[..., None], cols, torch.zeros_like(cols))


class VoteFlow(PillarModel):
    def __init__(self, config: VoteFlowConfig | None = None):
        super().__init__(config or VoteFlowConfig())
        c = self.config
        columns = 2 * PILLAR_CHANNELS + self.backbone.out_channels          # pseudo-images + U-Net: 128
        if c.use_voting:
            self.volconv = VolumeEncoder(*c.vote_bins, hidden=c.vol_conv_hidden_dim)
            columns += VOLUME_CHANNELS
        self.decoder = VoteFlowDecoder(columns, c.decoder_layers)

    def forward(self, frames: Frames) -> FlowPrediction:
        ego = self.ego_compensation(frames)
        moved = ego.points
        B = frames.batch_size
        enc = []
        for f in range(2):   # P_t−1, P_t in the ego frame of P_t; same encoder weights
            exclude = None if frames.ground_mask is None else frames.ground_mask[f]
            vox, rows, _, vfeat = self.embedder(moved[f], frames.batch_index(f), exclude)
            enc.append((vox, rows, self.embedder.pseudo_image(vox.voxel_coords, vfeat, B)))
        (vox0, rows0, image_src), (vox1, _, image_dst) = enc
        if not rows0.numel():
            return ego.prediction(None, None, vox0.num_voxels)
        image_grid = self.backbone(image_src, image_dst)
        at = vox0.point_coords
        points0 = moved[0][rows0]
        offsets = points0 - self.pillar_centres(at, points0.dtype)
        feats = [torch.cat([gather_pillars(image_src, at), gather_pillars(image_dst, at)], 1),
                 gather_pillars(image_grid, at)]
        extras = {"pseudoimages_src": image_src, "pseudoimages_dst": image_dst, "pseudoimages_grid": image_grid,
                  "points_src_offset": offsets, "point_rows": rows0}
        if self.config.use_voting:
            vol_feats, vote_extras = self.vote(vox0, vox1, image_src, image_dst)
            feats.insert(0, vol_feats)
            extras.update(vote_extras)
        residual = self.decoder(torch.cat(feats, 1), offsets)
        # num_delta_voxels: the occupied pillars of P_t−1
        return ego.prediction(rows0, residual, vox0.num_voxels, extras)

    def vote(self, vox0: VoxelAssignment, vox1: VoxelAssignment, image_src: torch.Tensor,
             image_dst: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(K, 64) volume features of each kept point of P_t−1 and the stage's intermediates."""
        c = self.config
        B = image_src.shape[0]
        nx, ny, _ = c.grid_size
        dst = PillarTable(vox1, B, (nx, ny))
        src = PillarTable(vox0, B, (nx, ny))
        if self.training:   # the reference pads P_t−1 to the batch's largest frame: its BatchNorm sees the zeros
            src = PillarTable(vox0, B, (nx, ny), rows=max(src.rows, dst.rows))
        L, m, n = src.rows, c.src_neighbours, c.dst_candidates
        dev = image_src.device
        knn_src = torch.full((B, L, m), -1, dtype=torch.int64, device=dev)
        knn_dst = torch.full((B, L, n), -1, dtype=torch.int64, device=dev)
        with torch.no_grad():
            for b in range(B):
                cells_src, cells_dst = src.sample(b), dst.sample(b)
                k = len(cells_src)
                if c.use_ball_query:
                    knn_src[b, :k] = ball_query_cells(cells_src, cells_src, m, c.neighbour_radius, (ny, nx))
                else:
                    knn_src[b, :k] = knn_cells(cells_src, cells_src, m, (ny, nx), ties=c.knn_ties)
                knn_dst[b, :k] = ball_query_cells(cells_src, cells_dst, n, c.candidate_radius, (ny, nx))
        feats_src, feats_dst = src.columns(image_src), dst.columns(image_dst)        # (B, L, 32), (B, Q, 32)
        corr = torch.cat([self.similarity(feats_src[:, i:i + _CHUNK], feats_dst, knn_dst[:, i:i + _CHUNK])
                          for i in range(0, L, _CHUNK)], dim=1)                   # (B, L, n)
        h, w = c.vote_bins
        votes = hough_votes_pooled(corr[..., None], src.cells, dst.cells, knn_src, knn_dst, h, w)
        vols = self.volconv(votes)                                                 # (B, L, 64)
        extras = {"feats_voxel_src": feats_src, "feats_voxel_dst": feats_dst, "corr": corr,
                  "voxels_src": src.cells, "voxels_dst": dst.cells, "knn_idxs_src": knn_src,
                  "knn_idxs_dst": knn_dst, "voting_vol": votes, "points_src_voxel_idx": src.point_pillar}
        return vols[src.point_sample, src.point_pillar], extras

    @staticmethod
    def similarity(feats_src: torch.Tensor, feats_dst: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
        """(B, l, n) cosine similarity of each pillar's column with its candidates' (0 for a padded one)."""
        B = feats_dst.shape[0]
        ok = cand >= 0
        g = feats_dst[torch.arange(B, device=cand.device)[:, None, None], cand.clamp(min=0)]   # (B, l, n, C)
        g = torch.where(ok[..., None], g, torch.zeros_like(g))
        return F.cosine_similarity(feats_src[:, :, None, :], g, dim=-1)


register(VoteFlowConfig, VoteFlow)
