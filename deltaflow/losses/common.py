"""Shared pieces of the supervised losses: which points are supervised, speed classes, per-sample means.

Every loss works on the residual flow (SPEC §3): the network predicts ΔF = F − F_ego, the target is
ΔF_gt = flow_total − flow_ego, e_p = ‖ΔF̂_p − ΔF_gt,p‖₂ and the speed v_p = ‖ΔF_gt,p‖ / frame interval
(m/s, the interval comes from the batch). Points of all samples stay concatenated; per-sample means
use the batch offsets and scatter sums, never a Python loop over samples.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from deltaflow.categories import meta_class_lookup
from deltaflow.data.batch import FlowLabels, FlowPrediction

# DeFlow's three speed classes (m/s): v < 0.4, 0.4 ≤ v ≤ 1.0, v > 1.0 (its paper's "speed buckets"; not the
# 51 speed buckets of the bucket-normalized metric, deltaflow/metrics/bucketed.py).
SLOW_MPS = 0.4
FAST_MPS = 1.0
NUM_SPEED_CLASSES = 3


@dataclass
class SupervisedPoints:
    """The points a loss sees (network input points with a valid label), concatenated over the batch."""

    error: torch.Tensor        # (K,) e_p in metres per frame
    speed_mps: torch.Tensor    # (K,) ‖ΔF_gt‖ / frame interval
    sample: torch.Tensor       # (K,) int64 sample index 0..B−1
    meta_class: torch.Tensor   # (K,) int64 index into categories.META_CLASSES (ungrouped → BACKGROUND)
    category: torch.Tensor     # (K,) int64 AV2 category index 0..30
    instance: torch.Tensor     # (K,) int64, 0 = none, unique within a sample
    batch_size: int


def supervised_points(
    pred: FlowPrediction, labels: FlowLabels, frame_interval_s: float, use_flow_is_valid: bool = True
) -> SupervisedPoints:
    """Select the points the network saw (``pred.in_range``) and, by default, whose label is valid."""
    if frame_interval_s <= 0:
        raise ValueError(f"frame_interval_s must be > 0 seconds, got {frame_interval_s}")
    m = labels.flow_total.shape[0]
    if pred.flow_residual.shape[0] != m:
        raise ValueError(
            f"prediction has {pred.flow_residual.shape[0]} points but labels.flow_total has {m}: "
            f"labels must belong to frames.points[-2]"
        )
    counts = pred.offsets.diff()
    sample = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
    keep = pred.in_range
    if use_flow_is_valid:
        keep = keep & labels.is_valid
    gt_residual = labels.flow_total[keep] - pred.flow_ego[keep].to(labels.flow_total.dtype)
    error = torch.linalg.vector_norm(pred.flow_residual[keep] - gt_residual, dim=-1)
    speed = torch.linalg.vector_norm(gt_residual, dim=-1) / frame_interval_s
    category = labels.category[keep]
    lookup = torch.as_tensor(meta_class_lookup("BACKGROUND"), device=category.device)
    return SupervisedPoints(
        error=error,
        speed_mps=speed,
        sample=sample.to(error.device)[keep],
        meta_class=lookup[category],
        category=category,
        instance=labels.instance[keep],
        batch_size=len(counts),
    )


def speed_class(speed_mps: torch.Tensor) -> torch.Tensor:
    """0: v < 0.4, 1: 0.4 ≤ v ≤ 1.0, 2: v > 1.0 (m/s), as int64."""
    return (speed_mps >= SLOW_MPS).long() + (speed_mps > FAST_MPS).long()


def group_mean(values: torch.Tensor, group: torch.Tensor, num_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of ``values`` per group id in [0, num_groups) and the counts; an empty group has mean 0."""
    sums = values.new_zeros(num_groups).index_add(0, group, values)
    counts = torch.zeros(num_groups, dtype=torch.int64, device=values.device).index_add(
        0, group, torch.ones_like(group)
    )
    return sums / counts.clamp(min=1).to(values.dtype), counts
