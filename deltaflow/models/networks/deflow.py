"""DeFlow (Zhang et al., "DeFlow: Decoder of Scene Flow Network in Autonomous Driving", ICRA 2024).

FastFlow3D's pillar encoder and shared-weight 2D U-Net (deltaflow/models/blocks/pillars.py) with a GRU
point decoder: per point of P_t−1, the hidden state starts from its pillar's features of both
frames (64), the input is its encoded offset from the pillar centre (64); ``num_iters`` (4)
updates, then Linear(192→32) → GELU → Linear(32→3). Reference: 6,891,939 parameters.
"""
from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field
from torch import nn

from deltaflow.models.blocks.decoders import ConvGRU
from deltaflow.models.blocks.pillars import PillarConfig, PillarModel
from deltaflow.models.registry import register


class DeFlowConfig(PillarConfig):
    name: Literal["deflow"] = "deflow"
    num_iters: int = Field(4, ge=1, description="GRU refinement iterations of the decoder")


class ConvGRUDecoder(nn.Module):
    """before (C = both frames' 32-channel columns) and after (C, U-Net) at the point's pillar, and its
    offset → residual; C = 64. Names as the reference ``head``."""

    def __init__(self, channels: int = 64, num_iters: int = 4):
        super().__init__()
        self.offset_encoder = nn.Linear(3, channels)
        self.gru = ConvGRU(input_dim=channels, hidden_dim=2 * channels)
        self.decoder = nn.Sequential(nn.Linear(3 * channels, channels // 2), nn.GELU(), nn.Linear(channels // 2, 3))
        self.num_iters = num_iters

    def forward(self, before: torch.Tensor, after: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        # h₀ = [P_t−1 and P_t pseudo-image columns (before, 64), U-Net output (after, 64)].
        h = torch.cat([before, after], dim=1)
        x = self.offset_encoder(offsets)
        for _ in range(self.num_iters):
            h = self.gru(h, x)
        return self.decoder(torch.cat([h, x], dim=1))


class DeFlow(PillarModel):
    def __init__(self, config: DeFlowConfig | None = None):
        super().__init__(config or DeFlowConfig())
        self.head = ConvGRUDecoder(num_iters=self.config.num_iters)


register(DeFlowConfig, DeFlow)
