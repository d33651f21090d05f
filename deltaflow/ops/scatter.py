"""Segment reductions over a row index (sparse: no dense canvas)."""
from __future__ import annotations

import warnings

import torch

from deltaflow.ops.grouping import KeyGroups


def scatter_sum(values: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    out = values.new_zeros((num_segments,) + tuple(values.shape[1:]))
    return out.index_add_(0, index, values)


def sum_matrix(rows: torch.Tensor | None, num_rows: int, order: torch.Tensor | None = None,
               counts: torch.Tensor | None = None, values: torch.Tensor | None = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(num_rows × N) CSR matrix M with M[rows[i], i] = values[i] (1 by default): ``M @ X`` adds row i
    of X into output row ``rows[i]``. ``order`` (the columns sorted by row, stable) and ``counts``
    (columns per row) may be passed when already known."""
    if order is None:
        order = torch.argsort(rows, stable=True)
    if counts is None:
        counts = torch.bincount(rows, minlength=num_rows)
    crow = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])
    vals = (torch.ones(order.numel(), dtype=dtype, device=order.device) if values is None
            else values.to(dtype).index_select(0, order))
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the product used here is stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, order, vals, size=(num_rows, order.numel()), check_invariants=False)


class Segments:
    """N rows grouped into S segments (row i in segment ``index[i]``): per-segment sums and means.

    Without autograd on CPU a sum is one product with the (S × N) 0/1 — or weight — matrix in CSR
    form, whose rows are the segments' rows in ``order``: PyTorch's sparse-dense product reads each
    value row once and is about 4× faster than ``index_add_`` for 16 columns on this CPU (and row-
    parallel, so the result does not depend on the thread count). With autograd, or on GPU, it is
    ``index_add_``.
    """

    def __init__(self, groups: KeyGroups):
        self.groups = groups
        self._ones: dict[torch.dtype, torch.Tensor] = {}

    @property
    def index(self) -> torch.Tensor:
        """(N,) segment of each row."""
        return self.groups.inverse

    @property
    def counts(self) -> torch.Tensor:
        return self.groups.counts

    @property
    def order(self) -> torch.Tensor:
        return self.groups.order

    @property
    def num_segments(self) -> int:
        return int(self.counts.numel())

    def _use_csr(self, values: torch.Tensor) -> bool:
        return (values.device.type == "cpu" and values.dim() == 2 and values.shape[0] > 0
                and values.dtype in (torch.float32, torch.float64)
                and not (torch.is_grad_enabled() and values.requires_grad))

    def _matrix(self, dtype: torch.dtype, weights: torch.Tensor | None = None) -> torch.Tensor:
        return sum_matrix(None, self.num_segments, order=self.order, counts=self.counts, values=weights,
                          dtype=dtype)

    def sum(self, values: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """(S, C) Σ over each segment's rows of ``weights[i] · values[i]`` (weights default to 1)."""
        if not self._use_csr(values):
            rows = values if weights is None else values * weights.to(values.dtype)[:, None]
            return scatter_sum(rows, self.index, self.num_segments)
        if weights is not None:
            return self._matrix(values.dtype, weights) @ values
        if values.dtype not in self._ones:
            self._ones[values.dtype] = self._matrix(values.dtype)
        return self._ones[values.dtype] @ values

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """(S, C) mean of each segment's rows (segments without rows give 0)."""
        denom = self.counts.clamp(min=1).to(values.dtype)
        return self.sum(values) / denom[:, None]
