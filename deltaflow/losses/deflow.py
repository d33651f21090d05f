"""DeFlow motion-aware loss (SPEC §3): mean error of each speed class, summed; an empty class adds 0."""
from __future__ import annotations

import torch

from deltaflow.losses.common import NUM_SPEED_CLASSES, SupervisedPoints, group_mean, speed_class


def deflow_loss_per_sample(points: SupervisedPoints) -> torch.Tensor:
    """(B,) Σ_b mean(e | sample, bucket b) for the buckets v < 0.4, 0.4 ≤ v ≤ 1.0, v > 1.0 m/s."""
    group = points.sample * NUM_SPEED_CLASSES + speed_class(points.speed_mps)
    means, _ = group_mean(points.error, group, points.batch_size * NUM_SPEED_CLASSES)
    return means.view(points.batch_size, NUM_SPEED_CLASSES).sum(dim=1)
