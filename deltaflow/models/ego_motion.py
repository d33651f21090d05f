"""Ego-motion flow: the baseline that predicts a zero residual, so every point moves with the ego
motion only (F = T·p − p, T = pose_t⁻¹·pose_t−1, float64 unless ``ego_precision: reference``). It scores exactly 1.0 on the
dynamic bucket-normalized EPE by construction (SPEC §6)."""
from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field, model_validator

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.geometry import relative_poses
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.config import EgoCompensatedConfig
from deltaflow.models.registry import register
from deltaflow.models.residual_flow import residual_flow_prediction


class EgoMotionConfig(EgoCompensatedConfig):
    name: Literal["ego-motion"] = "ego-motion"
    num_frames: int = Field(2, description="frames it takes (only P_t−1 and P_t are used); ≥ 2")

    @model_validator(mode="after")
    def _check(self):
        if self.num_frames < 2:
            raise ValueError(f"num_frames must be ≥ 2 (P_t−1 and P_t), got {self.num_frames}")
        return self


class EgoMotionFlow(SceneFlowModel):
    def __init__(self, config: EgoMotionConfig | None = None):
        super().__init__()
        self.config = config or EgoMotionConfig()
        # No weights; the buffer carries the device that `load(..., device=)` chose.
        self.register_buffer("_device_anchor", torch.zeros(0), persistent=False)

    def forward(self, frames: Frames) -> FlowPrediction:
        if frames.num_frames != self.config.num_frames:
            raise ValueError(f"batch has {frames.num_frames} frames, model expects num_frames={self.config.num_frames}")
        rel = relative_poses(frames.poses, self.config.ego_precision)
        return residual_flow_prediction(frames, rel, self.config.ego_precision, None, None, 0)


register("ego-motion", EgoMotionConfig, EgoMotionFlow)
