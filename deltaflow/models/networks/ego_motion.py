"""Ego-motion flow: the baseline that predicts a zero residual, so every point moves with the ego
motion only (F = T·p − p, T = pose_t⁻¹·pose_t−1, float64 unless ``ego_precision: reference``). It scores exactly 1.0 on the
dynamic bucket-normalized EPE by construction (SPEC §6)."""
from __future__ import annotations

from typing import Literal

import torch
from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.config import EgoCompensatedConfig
from deltaflow.models.registry import register


class EgoMotionConfig(EgoCompensatedConfig):
    """Takes ``num_frames`` ≥ 2 frames (default 2); only P_t−1 and P_t are used."""

    name: Literal["ego-motion"] = "ego-motion"


class EgoMotionFlow(SceneFlowModel):
    def __init__(self, config: EgoMotionConfig | None = None):
        super().__init__()
        self.config = config or EgoMotionConfig()
        # No weights; the buffer carries the device that `load(..., device=)` chose.
        self.register_buffer("_device_anchor", torch.zeros(0), persistent=False)

    def forward(self, frames: Frames) -> FlowPrediction:
        return self.ego_compensation(frames).prediction(None, None, 0)


register(EgoMotionConfig, EgoMotionFlow)
