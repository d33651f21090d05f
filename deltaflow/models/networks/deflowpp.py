"""DeFlow++ (SeFlow++'s network: Zhang et al., "HiMo: High-Speed Objects Motion Compensation in Point Clouds",
2025; OpenSceneFlow ``DeFlowPP``).

DeFlow with three frames (P_t−2, P_t−1, P_t): the same pillar encoder for every frame, the shared-weight 2D
U-Net fusing all three at every level (the reference's ``UNetThreeFrame``: decoder widths 768/384/192/96),
and DeFlow's GRU point decoder at 96 channels: per point of P_t−1 the hidden state starts from its pillar's
columns of the three pseudo-images (96) and of the U-Net output (96), the input is its offset from the
pillar centre encoded to 96; ``num_iters`` (2) updates, then Linear(288→48) → GELU → Linear(48→3).
Reference: 10,264,771 parameters. The reference's ``decoder_option: linear`` for this model does not run
(it builds the two-frame linear head), so only the GRU head exists here.
"""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from deltaflow.models.blocks.pillars import PILLAR_CHANNELS, PillarConfig, PillarModel
from deltaflow.models.networks.deflow import ConvGRUDecoder
from deltaflow.models.registry import register

NUM_FRAMES = 3


class DeFlowPPConfig(PillarConfig):
    name: Literal["deflowpp"] = "deflowpp"
    default_num_frames: ClassVar[int] = NUM_FRAMES
    exact_num_frames: ClassVar[int | None] = NUM_FRAMES
    num_iters: int = Field(2, ge=1, description="GRU refinement iterations of the decoder")


class DeFlowPP(PillarModel):
    def __init__(self, config: DeFlowPPConfig | None = None):
        super().__init__(config or DeFlowPPConfig())
        self.head = ConvGRUDecoder(channels=PILLAR_CHANNELS * NUM_FRAMES, num_iters=self.config.num_iters)


register(DeFlowPPConfig, DeFlowPP)
