"""Group rows by an int64 key (voxel keys, Δ-union keys): distinct keys, each row's group, sizes.

``group_keys(k)`` gives what ``torch.unique(k, sorted=True, return_inverse=True, return_counts=True)``
gives, plus the rows in group order, and is faster on CPU: voxel keys of one grid span far less than
2³¹, so they are sorted as int32 (offsets from the smallest key, or int32 keys as given: PyTorch's int32
stable sort takes about half the time of its int64 sort), and the groups are read off the sorted run
boundaries.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

_INT32_SPAN = 2**31 - 1


@dataclass
class KeyGroups:
    unique: torch.Tensor          # (U,) int64 distinct keys, ascending
    counts: torch.Tensor          # (U,) int64 rows per group
    order: torch.Tensor           # (N,) int64 rows sorted by group (stable: ascending row within a group)
    group_of_sorted: torch.Tensor  # (N,) int64 group of row ``order[j]``
    starts: torch.Tensor          # (U,) position in ``order`` where each group begins

    @cached_property
    def inverse(self) -> torch.Tensor:
        """(N,) int64 group of each row (built on first use: the Δ union never needs it)."""
        inv = torch.empty_like(self.group_of_sorted)
        inv[self.order] = self.group_of_sorted
        return inv

    @property
    def first(self) -> torch.Tensor:
        """(U,) the first row of each group."""
        return self.order.index_select(0, self.starts)


def group_keys(keys: torch.Tensor) -> KeyGroups:
    """Groups of equal keys (int64, or int32 keys which are sorted as they are)."""
    if keys.dim() != 1:
        raise ValueError(f"keys must be 1-D, got shape {tuple(keys.shape)}")
    n = keys.numel()
    if n == 0:
        empty = keys.new_zeros(0, dtype=torch.int64)
        return KeyGroups(empty, empty, empty, empty, empty)
    lo_i = 0
    if keys.dtype == torch.int64 and keys.device.type == "cpu":
        lo, hi = torch.aminmax(keys)
        if int(hi) - int(lo) <= _INT32_SPAN:
            lo_i = int(lo)
            keys = (keys - lo_i).to(torch.int32)
    sorted_keys, order = torch.sort(keys, stable=True)
    is_start = torch.empty(n, dtype=torch.bool, device=keys.device)
    is_start[0] = True
    torch.ne(sorted_keys[1:], sorted_keys[:-1], out=is_start[1:])
    group_of_sorted = torch.cumsum(is_start, 0).sub_(1)
    starts = torch.nonzero(is_start).squeeze(1)
    unique = sorted_keys.index_select(0, starts).to(torch.int64).add_(lo_i)
    counts = torch.diff(starts, append=torch.tensor([n], device=keys.device))
    return KeyGroups(unique, counts, order, group_of_sorted, starts)
