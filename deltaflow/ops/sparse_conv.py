"""Sparse convolution modules. They own the weights (spconv layout) and delegate to the backend."""
from __future__ import annotations

import math

import torch
from torch import nn

from deltaflow.ops.backend import get_backend
from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d
from deltaflow.ops.sparse_tensor import SparseTensor


def _tuple(v, ndim: int) -> tuple[int, ...]:
    return tuple(v) if isinstance(v, (tuple, list)) else (int(v),) * ndim


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size, bias: bool, ndim: int):
        super().__init__()
        self.in_channels, self.out_channels, self.ndim = in_channels, out_channels, ndim
        self.kernel_size = _tuple(kernel_size, ndim)
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"


class SubMConv(_SparseConvBase):
    """Submanifold conv: output sites = input sites."""

    def __init__(self, in_channels, out_channels, kernel_size=3, bias=False, ndim=3):
        super().__init__(in_channels, out_channels, kernel_size, bias, ndim)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return get_backend(x.features.device).subm_conv(self, x)


class StridedConv(_SparseConvBase):
    """Strided sparse conv (the U-Nets' down-sampling): kernel = stride by default; with ``padding`` or a
    kernel larger than the stride, spconv's regular conv (SSF's k3 s2 p1)."""

    def __init__(self, in_channels, out_channels, kernel_size=2, stride=None, bias=False, ndim=3, padding=0):
        super().__init__(in_channels, out_channels, kernel_size, bias, ndim)
        self.stride = _tuple(stride if stride is not None else kernel_size, ndim)
        self.padding = _tuple(padding, ndim)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return get_backend(x.features.device).strided_conv(self, x)


class InverseConv(_SparseConvBase):
    """Inverse of the StridedConv that produced this level: back to exactly its input sites. ``stride``:
    that conv's (default = the kernel), which names the finer level on the spconv backend."""

    def __init__(self, in_channels, out_channels, kernel_size=2, bias=False, ndim=3, stride=None):
        super().__init__(in_channels, out_channels, kernel_size, bias, ndim)
        self.stride = _tuple(stride if stride is not None else kernel_size, ndim)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return get_backend(x.features.device).inverse_conv(self, x)


class SparseBatchNorm(FixedOrderBatchNorm1d):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace_features(super().forward(x.features))


class SparseReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace_features(super().forward(x.features))


class SparseSequential(nn.Sequential):
    """nn.Sequential whose numbered children keep the reference's state-dict names (``0.weight``, ``1.…``)."""
