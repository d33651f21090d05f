"""FastFlow3D (Jund et al., "Scalable Scene Flow from Point Clouds in the Real World", RA-L 2021).

Pillar encoder and shared-weight 2D U-Net (deltaflow/models/blocks/pillars.py) with a linear point decoder:
[pillar features of both frames (64), U-Net output (64), Linear(3→128) of the point's offset from the
pillar centre] → Linear(256→32) → GELU → Linear(32→3). Reference (OpenSceneFlow ``FastFlow3D``):
6,820,131 parameters.
"""
from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from deltaflow.models.blocks.pillars import PillarConfig, PillarModel
from deltaflow.models.registry import register


class FastFlow3DConfig(PillarConfig):
    name: Literal["fastflow3d"] = "fastflow3d"


class LinearDecoder(nn.Module):
    """Names as the reference ``head``; C = 64 channels of the pseudo-images and of the U-Net."""

    def __init__(self, channels: int = 64):
        super().__init__()
        self.offset_encoder = nn.Linear(3, 2 * channels)
        self.decoder = nn.Sequential(nn.Linear(4 * channels, 32), nn.GELU(), nn.Linear(32, 3))

    def forward(self, before: torch.Tensor, after: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([before, after, self.offset_encoder(offsets)], dim=1))


class FastFlow3D(PillarModel):
    def __init__(self, config: FastFlow3DConfig | None = None):
        super().__init__(config or FastFlow3DConfig())
        self.head = LinearDecoder()


register(FastFlow3DConfig, FastFlow3D)
