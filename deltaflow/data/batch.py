"""Typed samples and batches: the contract between data, models, losses, metrics and training.

Frames are always in explicit time order, oldest → newest: index 0 is P_{t−N}, index −2 is
P_{t−1} (the frame whose flow is predicted), index −1 is P_t. Points of several samples are
concatenated with batch offsets (no NaN padding): sample b of frame f is
``points[f][offsets[f][b]:offsets[f][b + 1]]``. Each frame's points are in that frame's own ego
frame; ``poses`` are ego→world (``world_SE3_ego``) in float64, so ego compensation happens once,
in float64, inside the model (SPEC §1).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class FrameSample:
    """One sweep of one sample (numpy, as read from disk)."""

    points: np.ndarray            # (N, 3) float32, own ego frame
    pose: np.ndarray              # (4, 4) float64 world_SE3_ego
    ground_mask: np.ndarray       # (N,) bool, True = ground
    timestamp: int                # ns (or the file's key)
    dynamic: np.ndarray | None = None   # (N,) bool self-supervision label (DUFOMap), when read
    cluster: np.ndarray | None = None   # (N,) int64 cluster of the dynamic points, 0 = none, when read


@dataclass
class FlowLabelSample:
    """Ground truth for the points of P_{t−1} (numpy)."""

    flow_total: np.ndarray        # (N, 3) float32, metres per frame, ego motion included
    is_valid: np.ndarray          # (N,) bool
    category: np.ndarray          # (N,) uint8 AV2 index 0..30
    instance: np.ndarray          # (N,) int64, 0 = no instance


@dataclass
class SceneFlowSample:
    """A training/eval sample: ``frames`` oldest → newest; labels belong to ``frames[-2]``."""

    frames: list[FrameSample]
    labels: FlowLabelSample | None
    log_id: str
    frame_interval_s: float       # dataset property (0.1 for 10 Hz), never hard-coded downstream
    eval_mask: np.ndarray | None = None   # (N,) bool for frames[-2] when the dataset defines one


@dataclass
class Frames:
    """Frames of B samples, concatenated per time step (torch)."""

    points: list[torch.Tensor]            # F × (sum_b N_bf, 3) float32, own ego frame
    offsets: list[torch.Tensor]           # F × (B + 1,) int64
    poses: torch.Tensor                   # (B, F, 4, 4) float64 world_SE3_ego
    ground_mask: list[torch.Tensor] | None = None   # F × (sum_b N_bf,) bool; None = no ground given
    # Self-supervision labels per frame (deltaflow/data/selfsupervised.py); None = not read.
    dynamic: list[torch.Tensor] | None = None       # F × (sum_b N_bf,) bool
    cluster: list[torch.Tensor] | None = None       # F × (sum_b N_bf,) int64, 0 = none, unique per sample

    @property
    def num_frames(self) -> int:
        return len(self.points)

    @property
    def batch_size(self) -> int:
        return int(self.offsets[0].numel() - 1)

    def batch_index(self, f: int) -> torch.Tensor:
        """(sum_b N_bf,) int64 sample index of every point of frame ``f``."""
        counts = self.offsets[f].diff()
        return torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)

    def to(self, device: torch.device | str) -> "Frames":
        return Frames(
            points=[p.to(device) for p in self.points],
            offsets=[o.to(device) for o in self.offsets],
            poses=self.poses.to(device),
            ground_mask=None if self.ground_mask is None else [g.to(device) for g in self.ground_mask],
            dynamic=None if self.dynamic is None else [d.to(device) for d in self.dynamic],
            cluster=None if self.cluster is None else [c.to(device) for c in self.cluster],
        )


@dataclass
class FlowLabels:
    """Ground truth for the points of ``frames.points[-2]`` (torch, concatenated)."""

    flow_total: torch.Tensor              # (M, 3) float32 metres per frame, ego motion included
    is_valid: torch.Tensor                # (M,) bool
    category: torch.Tensor                # (M,) int64 AV2 index 0..30
    instance: torch.Tensor                # (M,) int64, 0 = none; unique within a sample only

    def to(self, device: torch.device | str) -> "FlowLabels":
        return FlowLabels(*(t.to(device) for t in (self.flow_total, self.is_valid, self.category, self.instance)))


@dataclass
class SceneFlowBatch:
    frames: Frames
    labels: FlowLabels | None
    log_ids: list[str]
    timestamps: torch.Tensor              # (B, F) int64
    frame_interval_s: float
    eval_mask: torch.Tensor | None = None  # (M,) bool for frames[-2]

    def to(self, device: torch.device | str) -> "SceneFlowBatch":
        return SceneFlowBatch(
            frames=self.frames.to(device),
            labels=None if self.labels is None else self.labels.to(device),
            log_ids=self.log_ids,
            timestamps=self.timestamps,
            frame_interval_s=self.frame_interval_s,
            eval_mask=None if self.eval_mask is None else self.eval_mask.to(device),
        )


@dataclass
class FlowPrediction:
    """Model output for the points of ``frames.points[-2]`` (all of them, ground and out-of-range included)."""

    flow_total: torch.Tensor              # (M, 3) = flow_ego + flow_residual
    flow_ego: torch.Tensor                # (M, 3) T·p − p, computed in float64
    flow_residual: torch.Tensor           # (M, 3); 0 for ground and out-of-range points
    offsets: torch.Tensor                 # (B + 1,)
    in_range: torch.Tensor                # (M,) bool: the points the network saw (non-ground, inside the grid)
    num_delta_voxels: int
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # debugging intermediates


def offsets_from_counts(counts: list[int] | np.ndarray | torch.Tensor) -> torch.Tensor:
    counts = torch.as_tensor(np.asarray(counts), dtype=torch.int64)
    return torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
