"""Sparse MinkUNet backbone (SPEC §2.5), with the reference's module names so its checkpoints load.

Planes [p0 … p9]: input p0 → conv_input (p1) → 4 stride-2 stages (p1, p2, p3, p4 channels out) →
4 up stages (p5 … p8) each: inverse conv back to the matching level, concatenate the skip, residual
blocks. ``num_layer`` = residual blocks per stage (4 down, 4 up; the 9th entry is unused by the
reference and kept for its configs). Every conv of one level reuses one kernel map.
"""
from __future__ import annotations

from torch import nn

from deltaflow.ops.sparse_conv import (
    InverseConv,
    SparseBatchNorm,
    SparseReLU,
    SparseSequential,
    StridedConv,
    SubMConv,
)
from deltaflow.ops.sparse_tensor import SparseTensor


class DownBlock(nn.Module):
    """Strided conv k2 s2 → BN → ReLU (reference ``BasicConvolutionBlock``)."""

    def __init__(self, channels_in: int, channels_out: int):
        super().__init__()
        self.net = SparseSequential(StridedConv(channels_in, channels_out, 2, 2), SparseBatchNorm(channels_out),
                                    SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.net(x)


class UpBlock(nn.Module):
    """Inverse conv k2 → BN → ReLU (reference ``BasicDeconvolutionBlock``)."""

    def __init__(self, channels_in: int, channels_out: int):
        super().__init__()
        self.net = SparseSequential(InverseConv(channels_in, channels_out, 2), SparseBatchNorm(channels_out),
                                    SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.net(x)


class ResidualBlock(nn.Module):
    """SubM k3 → BN → ReLU → SubM k3 → BN, + identity (or 1×1 SubM with bias + BN), ReLU."""

    def __init__(self, channels_in: int, channels_out: int):
        super().__init__()
        self.net = SparseSequential(
            SubMConv(channels_in, channels_out, 3), SparseBatchNorm(channels_out), SparseReLU(),
            SubMConv(channels_out, channels_out, 3), SparseBatchNorm(channels_out),
        )
        self.downsample = None
        if channels_in != channels_out:
            self.downsample = SparseSequential(SubMConv(channels_in, channels_out, 1, bias=True),
                                               SparseBatchNorm(channels_out))
        self.relu = nn.ReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        identity = x.features if self.downsample is None else self.downsample(x).features
        out = self.net(x)
        return out.replace_features(self.relu(out.features + identity))


def _res_layers(channels_in: int, channels_out: int, count: int) -> list[ResidualBlock]:
    return [ResidualBlock(channels_in if i == 0 else channels_out, channels_out) for i in range(count)]


def _concat(up: SparseTensor, skip: SparseTensor) -> SparseTensor:
    # The inverse conv returns exactly the skip level's sites, in the same row order.
    import torch

    return up.replace_features(torch.cat([up.features, skip.features], dim=1))


class MinkUNet(nn.Module):
    def __init__(self, planes=(16, 32, 64, 128, 256, 256, 128, 64, 32, 16), num_layer=(2,) * 9):
        super().__init__()
        p = list(planes)
        c0 = p[1]
        self.conv_input = SparseSequential(
            SubMConv(p[0], c0, 3), SparseBatchNorm(c0), SparseReLU(),
            SubMConv(c0, c0, 3), SparseBatchNorm(c0), SparseReLU(),
        )
        down_out = [p[2], p[3], p[4], p[5]]
        ch = c0
        stages = []
        for k in range(4):
            stages.append(nn.Sequential(DownBlock(ch, ch), *_res_layers(ch, down_out[k], num_layer[k])))
            ch = down_out[k]
        self.stage1, self.stage2, self.stage3, self.stage4 = stages
        skips = [down_out[2], down_out[1], down_out[0], c0]  # x3, x2, x1, conv_input
        up_out = [p[6], p[7], p[8], p[9]]
        ups = []
        for k in range(4):
            ups.append(nn.ModuleList([
                UpBlock(ch, up_out[k]),
                nn.Sequential(*_res_layers(up_out[k] + skips[k], up_out[k], num_layer[4 + k])),
            ]))
            ch = up_out[k]
        self.up1, self.up2, self.up3, self.up4 = ups
        self.out_channels = ch

    def forward(self, x: SparseTensor) -> SparseTensor:
        x0 = self.conv_input(x)
        x1 = self.stage1(x0)
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        x4 = self.stage4(x3)
        y = x4
        for up, skip in zip((self.up1, self.up2, self.up3, self.up4), (x3, x2, x1, x0)):
            y = up[1](_concat(up[0](y), skip))
        return y
