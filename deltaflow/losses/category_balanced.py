"""Category-balanced loss of ΔFlow (SPEC §3): L_C = Σ_c w_c Σ_b γ_b mean(e | c, b).

Paper weights cover the four dynamic meta-classes; background (and every category outside them) has
weight 0. The reference adds BACKGROUND 0.1 and folds ungrouped categories into background.
"""
from __future__ import annotations

import torch

from deltaflow.categories import META_CLASSES
from deltaflow.losses.common import NUM_SPEED_CLASSES, SupervisedPoints, group_mean, speed_class

SPEED_BUCKET_WEIGHTS = (0.1, 0.4, 0.5)  # γ for v < 0.4, 0.4 ≤ v ≤ 1.0, v > 1.0 m/s
CLASS_WEIGHTS_PAPER = {"BACKGROUND": 0.0, "CAR": 1.0, "OTHER_VEHICLES": 1.5, "PEDESTRIAN": 2.0, "WHEELED_VRU": 2.5}
CLASS_WEIGHTS_REFERENCE = {**CLASS_WEIGHTS_PAPER, "BACKGROUND": 0.1}


def class_weight_tensor(weights: dict[str, float], device: torch.device | str | None = None) -> torch.Tensor:
    """(len(META_CLASSES),) weights in META_CLASSES order."""
    return torch.tensor([weights[m] for m in META_CLASSES], dtype=torch.float32, device=device)


def category_balanced_loss_per_sample(points: SupervisedPoints, class_weights: dict[str, float]) -> torch.Tensor:
    """(B,) Σ_c w_c Σ_b γ_b mean(e | sample, meta-class c, bucket b); empty (c, b) cells add 0."""
    num_classes = len(META_CLASSES)
    cells = num_classes * NUM_SPEED_CLASSES
    group = points.sample * cells + points.meta_class * NUM_SPEED_CLASSES + speed_class(points.speed_mps)
    means, _ = group_mean(points.error, group, points.batch_size * cells)
    w = class_weight_tensor(class_weights, points.error.device).to(points.error.dtype)
    gamma = torch.tensor(SPEED_BUCKET_WEIGHTS, dtype=points.error.dtype, device=points.error.device)
    cell_weight = w[:, None] * gamma[None, :]                    # (C, 3)
    return (means.view(points.batch_size, num_classes, NUM_SPEED_CLASSES) * cell_weight).sum(dim=(1, 2))
