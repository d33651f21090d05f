"""SSF's sparse backbone: the reference's ``SimpleSparseUNet`` (SST / mmdet3d's Part-A² ``SparseUNet`` without
its dense head), with the reference's module names so its checkpoints load.

Sites are ``[b, z, y, x]`` on the grid (Z, Y, X), the reference's order, so the spconv weights
``[C_out, kz, ky, kx, C_in]`` apply as they are. Every conv is 3×3×3 (on SSF's one-voxel-high grid only the
central z slice meets a neighbour) followed by BatchNorm1d(eps 1e-3, momentum 0.01) and ReLU. Encoder: a
SubM input conv, then six stages, each but the first opening with a strided conv (kernel 3, stride 2,
padding 1). Decoder, from the coarsest stage up: a residual SubM block on the stage's encoder output
(``lateral_layer``), concatenated after the incoming features, a SubM merge conv, plus the concatenation
with each pair of adjacent channels (2k, 2k + 1) summed (``reduce_channel``), then the inverse of the
stage's strided conv (a SubM conv at the first stage). The output has the input's sites, in its row order.
"""
from __future__ import annotations

import torch
from torch import nn

from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d
from deltaflow.ops.sparse_conv import (
    InverseConv,
    SparseBatchNorm,
    SparseReLU,
    SparseSequential,
    StridedConv,
    SubMConv,
)
from deltaflow.ops.sparse_tensor import SparseTensor

BN_EPS, BN_MOMENTUM = 1e-3, 0.01   # the reference's naiveSyncBN1d
KERNEL, STRIDE, PADDING = 3, 2, 1
# The reference SSF's widths (hard-coded in its ssf.py): per stage, the convs' output channels.
ENCODER_CHANNELS = ((128,), (128, 128), (128, 128), (128, 128, 128), (256, 256, 256), (256, 256, 256))
# Per decoder stage (coarsest first): lateral block, merge conv, up-sampling conv.
DECODER_CHANNELS = ((256, 256, 256), (256, 256, 128), (128, 128, 128), (128, 128, 128), (128, 128, 128),
                    (128, 128, 128))


def batch_norm(channels: int) -> SparseBatchNorm:
    return SparseBatchNorm(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


def conv_block(conv: nn.Module, channels_out: int) -> SparseSequential:
    """conv → BN → ReLU (the reference's ``make_sparse_convmodule``; names ``0``, ``1``)."""
    return SparseSequential(conv, batch_norm(channels_out), SparseReLU(inplace=True))


class SparseBasicBlock(nn.Module):
    """Residual block of two SubM 3×3×3 convs (mmdet ``BasicBlock`` names: conv1, bn1, conv2, bn2)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = SubMConv(channels, channels, KERNEL)
        self.bn1 = FixedOrderBatchNorm1d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)   # on the features
        self.conv2 = SubMConv(channels, channels, KERNEL)
        self.bn2 = FixedOrderBatchNorm1d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.conv1(x)
        out = out.replace_features(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_features(self.relu(self.bn2(out.features) + x.features))


def reduce_channel(features: torch.Tensor, channels_out: int) -> torch.Tensor:
    """(N, C) → (N, channels_out): each group of C / channels_out adjacent channels summed (the reference's
    ``view(n, out, -1).sum(2)``: pairs (2k, 2k + 1) when C = 2 · channels_out)."""
    n, c = features.shape
    if c % channels_out:
        raise ValueError(f"cannot reduce {c} channels to {channels_out}")
    return features.view(n, channels_out, c // channels_out).sum(dim=2)


class SimpleSparseUNet(nn.Module):
    """Reference ``SimpleSparseUNet`` as SSF builds it: 64 input channels, 128 output channels."""

    def __init__(self, in_channels: int = 64, base_channels: int = 64):
        super().__init__()
        self.conv_input = conv_block(SubMConv(in_channels, base_channels, KERNEL), base_channels)
        self.encoder_layers = nn.Module()   # a plain container: the stages are called one by one
        c = base_channels
        for i, stage in enumerate(ENCODER_CHANNELS):
            blocks = []
            for j, c_out in enumerate(stage):
                conv = (StridedConv(c, c_out, KERNEL, STRIDE, padding=PADDING) if i and not j
                        else SubMConv(c, c_out, KERNEL))
                blocks.append(conv_block(conv, c_out))
                c = c_out
            self.encoder_layers.add_module(f"encoder_layer{i + 1}", SparseSequential(*blocks))
        stages = len(DECODER_CHANNELS)
        for i, (lateral, merge, up) in enumerate(DECODER_CHANNELS):
            level = stages - i
            if lateral != c or merge != c:   # the residual block and the reduced sum need c channels
                raise ValueError(f"decoder stage {level}: widths {lateral, merge, up} do not fit {c} channels")
            setattr(self, f"lateral_layer{level}", SparseBasicBlock(c))
            setattr(self, f"merge_layer{level}", conv_block(SubMConv(2 * c, merge, KERNEL), merge))
            # The last stage returns to the input sites with a SubM conv, the others invert their strided conv.
            upsample = (SubMConv(c, up, KERNEL) if level == 1 else InverseConv(c, up, KERNEL, stride=STRIDE))
            setattr(self, f"upsample_layer{level}", conv_block(upsample, up))
            c = up
        self.out_channels = c

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.conv_input(x)
        encoded = []
        for stage in self.encoder_layers.children():
            x = stage(x)
            encoded.append(x)
        for level in range(len(encoded), 0, -1):
            lateral = getattr(self, f"lateral_layer{level}")(encoded[level - 1])
            # [incoming | lateral]: the incoming tensor has this stage's sites in the same rows (the inverse
            # conv returns exactly the sites its strided conv started from).
            cat = lateral.replace_features(torch.cat([x.features, lateral.features], dim=1))
            merged = getattr(self, f"merge_layer{level}")(cat)
            summed = merged.replace_features(merged.features + reduce_channel(cat.features, merged.features.shape[1]))
            x = getattr(self, f"upsample_layer{level}")(summed)
        return x
