"""Kernel maps of the torch sparse-convolution backend: for each kernel offset, which input row feeds which
output row. Computed once per (level, kernel) and kept in the tensor's ``cache`` for every convolution of
that resolution.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from deltaflow.ops.sparse_tensor import SparseTensor
from deltaflow.ops.voxelize import coords_from_keys, key_strides, linear_keys


@dataclass
class SubmMap:
    """Pairs of a submanifold conv: for kernel offset k, ``out[out_idx[k]] += W_k · in[in_idx[k]]``."""

    in_idx: list[torch.Tensor]
    out_idx: list[torch.Tensor]
    center: int          # index of the zero offset (identity pairs, handled without gather)
    kernel_volume: int

    def num_pairs(self) -> int:
        return sum(int(i.numel()) for i in self.in_idx)


@dataclass
class DownMap:
    """Pairs of a strided conv (kernel == stride: every input row feeds exactly one output row; a padded or
    overlapping kernel: an input row may feed several)."""

    in_idx: list[torch.Tensor]   # per kernel offset: input rows
    out_idx: list[torch.Tensor]  # per kernel offset: output rows
    out_coords: torch.Tensor
    out_shape: tuple[int, ...]
    in_coords: torch.Tensor      # kept so the inverse conv returns to exactly these rows
    in_shape: tuple[int, ...]
    in_level: tuple[int, ...]

    def num_pairs(self) -> int:
        return sum(int(i.numel()) for i in self.in_idx)



def _sorted_keys(x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
    cache_key = ("sorted", x.level)
    if cache_key not in x.cache.maps:
        x.cache.maps[cache_key] = torch.sort(x.keys)
    return x.cache.maps[cache_key]


def subm_map(x: SparseTensor, kernel_size: tuple[int, ...]) -> SubmMap:
    """Kernel map of a submanifold conv (output sites = input sites, kernel centred).

    The neighbour of a site at offset δ has linear key ``key + Σ_d δ_d·stride_d`` (when it lies inside the
    grid on every axis), so each offset is one binary search of the sorted keys shifted by a constant.
    Offsets δ and −δ have mirrored pairs (i sees j at δ iff j sees i at −δ), so only the first half of
    the kernel is searched and the other half is the same pairs swapped.
    """
    key = ("subm", x.level, tuple(kernel_size))
    if key in x.cache.maps:
        return x.cache.maps[key]
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"submanifold kernels must be odd, got {kernel_size}")
    skeys, order = _sorted_keys(x)
    n = x.coords.shape[0]
    coords = x.coords.index_select(0, order)  # sites in key order: the searches read memory in order
    strides = key_strides(x.spatial_shape)
    fits: dict[tuple[int, int], torch.Tensor] = {}  # (axis, δ) → sites whose neighbour stays on the grid

    def fits_axis(d: int, delta: int) -> torch.Tensor:
        if (d, delta) not in fits:
            c = coords[:, d + 1]
            fits[d, delta] = (c >= -delta) if delta < 0 else (c < int(x.spatial_shape[d]) - delta)
        return fits[d, delta]

    centre = [k // 2 for k in kernel_size]
    volume = 1
    for k in kernel_size:
        volume *= k
    no_pairs = torch.empty(0, dtype=torch.int64, device=x.coords.device)
    in_idx: list[torch.Tensor] = [no_pairs] * volume
    out_idx: list[torch.Tensor] = [no_pairs] * volume
    centre_index = volume // 2  # the middle of the row-major offset order
    all_rows = torch.arange(n, device=x.coords.device)
    in_idx[centre_index] = out_idx[centre_index] = all_rows
    for k, offset in enumerate(itertools.product(*[range(s) for s in kernel_size])):
        if k >= centre_index or n == 0:
            break
        delta = [o - c for o, c in zip(offset, centre)]
        shift = sum(dl * st for dl, st in zip(delta, strides))
        query = skeys + shift
        pos = torch.searchsorted(skeys, query).clamp_(max=n - 1)
        found = skeys.index_select(0, pos) == query
        for d, dl in enumerate(delta):
            if dl:
                found &= fits_axis(d, dl)
        sites = torch.nonzero(found).squeeze(1)
        out_rows, in_rows = order.index_select(0, sites), order.index_select(0, pos.index_select(0, sites))
        out_idx[k], in_idx[k] = out_rows, in_rows
        out_idx[volume - 1 - k], in_idx[volume - 1 - k] = in_rows, out_rows  # the mirrored offset −δ
    m = SubmMap(in_idx, out_idx, centre_index, volume)
    x.cache.maps[key] = m
    return m


def down_map(x: SparseTensor, kernel_size: tuple[int, ...], stride: tuple[int, ...],
             padding: tuple[int, ...] | None = None) -> DownMap:
    """Kernel map of a strided conv: kernel == stride without padding (each input → one output), else
    spconv's general rule (``padded_down_map``)."""
    padding = tuple(padding) if padding is not None else (0,) * len(kernel_size)
    key = ("down", x.level, tuple(kernel_size), tuple(stride)) + ((padding,) if any(padding) else ())
    if key in x.cache.maps:
        return x.cache.maps[key]
    if tuple(kernel_size) != tuple(stride) or any(padding):
        m = padded_down_map(x, kernel_size, stride, padding)
        _remember_down(x, key, m, kernel_size, stride)
        return m
    s = torch.tensor(stride, device=x.coords.device)
    out_shape = tuple((n - k) // st + 1 for n, k, st in zip(x.spatial_shape, kernel_size, stride))
    coarse = x.coords.clone()
    coarse[:, 1:] = torch.div(x.coords[:, 1:], s, rounding_mode="floor")
    # Where an axis is not divisible by the stride, the last slab has no output site: spconv drops
    # those inputs (and its inverse conv returns zeros there). Reproduced exactly for reference grids.
    fits = (coarse[:, 1:] < torch.tensor(out_shape, device=s.device)).all(dim=1)
    rows = torch.nonzero(fits).squeeze(1)
    out_keys, inverse = torch.unique(linear_keys(coarse[rows], out_shape), sorted=True, return_inverse=True)
    rem = x.coords[rows, 1:] % s
    kidx = torch.zeros(rows.numel(), dtype=torch.int64, device=s.device)
    for d, k in enumerate(kernel_size):
        kidx = kidx * k + rem[:, d]
    order = torch.argsort(kidx, stable=True)
    counts = torch.bincount(kidx, minlength=int(torch.prod(torch.tensor(kernel_size))))
    in_idx = [rows[i] for i in torch.split(order, counts.tolist())]
    out_idx = [inverse[i] for i in torch.split(order, counts.tolist())]
    m = DownMap(in_idx, out_idx, coords_from_keys(out_keys, out_shape), out_shape, x.coords, x.spatial_shape,
                x.level)
    _remember_down(x, key, m, kernel_size, stride)
    return m


def _remember_down(x: SparseTensor, key: tuple, m: DownMap, kernel_size, stride) -> None:
    x.cache.maps[key] = m
    # The inverse conv of the coarse level finds the map under the coarse level's name.
    coarse_level = tuple(l * st for l, st in zip(x.level, stride))
    x.cache.maps[("up", coarse_level, tuple(kernel_size))] = m


def padded_down_map(x: SparseTensor, kernel_size: tuple[int, ...], stride: tuple[int, ...],
                    padding: tuple[int, ...]) -> DownMap:
    """spconv's regular sparse conv: ``out(o) = Σ_k W_k · in(o·s − p + k)`` on the output grid
    ``⌊(n + 2p − K) / s⌋ + 1`` per axis; the output sites are every o that some input reaches, sorted by
    key (spconv's own row order differs; no value depends on it). Per kernel offset k (row-major), an
    input site i feeds o = (i + p − k) / s where that is a whole number inside the output grid."""
    dev = x.coords.device
    out_shape = tuple((n + 2 * p - k) // s + 1 for n, k, s, p in zip(x.spatial_shape, kernel_size, stride, padding))
    cells = x.coords[:, 1:]
    s_t = torch.tensor(stride, device=dev)
    hi = torch.tensor(out_shape, device=dev)
    rows_k, coarse_k = [], []
    for offset in itertools.product(*[range(k) for k in kernel_size]):
        shifted = cells + torch.tensor([p - k for p, k in zip(padding, offset)], device=dev)
        o = torch.div(shifted, s_t, rounding_mode="floor")
        ok = ((shifted - o * s_t) == 0).all(dim=1) & (o >= 0).all(dim=1) & (o < hi).all(dim=1)
        rows = torch.nonzero(ok).squeeze(1)
        rows_k.append(rows)
        coarse_k.append(torch.cat([x.coords[rows, :1], o[rows]], dim=1))
    sizes = [int(r.numel()) for r in rows_k]
    out_keys, inverse = torch.unique(linear_keys(torch.cat(coarse_k), out_shape), sorted=True, return_inverse=True)
    out_idx = list(torch.split(inverse, sizes))
    return DownMap(rows_k, out_idx, coords_from_keys(out_keys, out_shape), out_shape, x.coords, x.spatial_shape,
                   x.level)


def inverse_map(x: SparseTensor, kernel_size: tuple[int, ...]) -> DownMap:
    key = ("up", x.level, tuple(kernel_size))
    if key not in x.cache.maps:
        raise KeyError(
            f"no strided conv with kernel {kernel_size} produced level {x.level}: an inverse conv needs the "
            f"kernel map of the matching strided conv of the same forward pass"
        )
    return x.cache.maps[key]
