"""The supervised losses as one callable: ``SceneFlowLoss(config)(pred, labels, frame_interval_s) → LossOutput``.

``train.loss.name`` picks the terms: ``deltaflow`` (ΔFlow's total L_deflow + L_C + L_I, SPEC §3), ``deflow``,
``fastflow3d`` or ``zeroflow``. Each term is computed per sample and then averaged over the batch (the
reference sums over the batch: ``reference_variant``).
"""
from __future__ import annotations

import torch

from deltaflow.data.batch import FlowLabels, FlowPrediction
from deltaflow.losses.category_balanced import (
    CLASS_WEIGHTS_PAPER,
    CLASS_WEIGHTS_REFERENCE,
    category_balanced_loss_per_sample,
)
from deltaflow.losses.common import supervised_points
from deltaflow.losses.config import LossConfig
from deltaflow.losses.deflow import deflow_loss_per_sample
from deltaflow.losses.fastflow3d import fastflow3d_loss_per_sample
from deltaflow.losses.instance import instance_loss_per_sample
from deltaflow.losses.output import LossOutput
from deltaflow.losses.zeroflow import zeroflow_loss_per_sample


class SceneFlowLoss:
    """A supervised scene-flow loss chosen by :class:`LossConfig`."""

    self_supervised = False

    def __init__(self, config: LossConfig | None = None):
        self.config = config or LossConfig()
        ref = self.config.reference_variant
        self.class_weights = CLASS_WEIGHTS_REFERENCE if ref else CLASS_WEIGHTS_PAPER

    def _reduce(self, per_sample: torch.Tensor) -> torch.Tensor:
        return per_sample.sum() if self.config.reference_variant else per_sample.mean()

    def per_sample_terms(
        self, pred: FlowPrediction, labels: FlowLabels, frame_interval_s: float
    ) -> tuple[dict[str, torch.Tensor], int]:
        cfg = self.config
        ref = cfg.reference_variant
        pts = supervised_points(pred, labels, frame_interval_s, use_flow_is_valid=not ref)
        if cfg.name == "deflow":
            terms = {"deflow": deflow_loss_per_sample(pts)}
        elif cfg.name == "fastflow3d":
            terms = {"fastflow3d": fastflow3d_loss_per_sample(pts)}
        elif cfg.name == "zeroflow":
            terms = {"zeroflow": zeroflow_loss_per_sample(pts)}
        else:
            terms = {
                "deflow": deflow_loss_per_sample(pts),
                "category": category_balanced_loss_per_sample(pts, self.class_weights),
                "instance": instance_loss_per_sample(
                    pts,
                    self.class_weights,
                    detach_exp=not ref,
                    exp_max=None if ref else cfg.instance_exp_max,
                    include_id_zero=ref,
                ),
            }
        return terms, int(pts.error.numel())

    def __call__(self, pred: FlowPrediction, labels: FlowLabels, frame_interval_s: float) -> LossOutput:
        per_sample, n = self.per_sample_terms(pred, labels, frame_interval_s)
        reduced = {k: self._reduce(v) for k, v in per_sample.items()}
        total = torch.stack(list(reduced.values())).sum()
        return LossOutput(total=total, terms={k: v.detach() for k, v in reduced.items()}, num_points=n)
