"""A sparse tensor: features at integer coordinates, with the cache of kernel maps its convolutions share.

Coordinates are ``[b, c_0, …, c_{D−1}]`` rows (D = 3 for ΔFlow, 4 for Flow4D's space-time grid).
A backend computes kernel maps once per (level, kernel) and keeps them in ``cache`` so that every
convolution of that resolution reuses them (OpenPCDet's ``indice_key`` idea; the reference rebuilds
them per conv); the cache travels with the tensor through one forward pass. The maps themselves are
the torch backend's (deltaflow/ops/backend/kernel_maps.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from deltaflow.ops.voxelize import linear_keys


@dataclass
class KernelMapCache:
    maps: dict = field(default_factory=dict)
    # Pair counts of every conv run with these maps (for FLOP accounting in benchmarks).
    pair_log: list = field(default_factory=list)


@dataclass
class SparseTensor:
    features: torch.Tensor                 # (V, C)
    coords: torch.Tensor                   # (V, 1 + D) int64 [b, c...]
    spatial_shape: tuple[int, ...]
    batch_size: int
    level: tuple[int, ...] = ()            # cumulative stride; names the resolution for map reuse
    cache: KernelMapCache = field(default_factory=KernelMapCache)
    backend_state: object | None = None    # e.g. the spconv tensor on the spconv backend

    def __post_init__(self):
        if not self.level:
            self.level = (1,) * len(self.spatial_shape)

    def replace_features(self, features: torch.Tensor) -> "SparseTensor":
        if features.shape[0] != self.features.shape[0]:
            raise ValueError(f"feature rows {features.shape[0]} != active sites {self.features.shape[0]}")
        return SparseTensor(features, self.coords, self.spatial_shape, self.batch_size, self.level,
                            self.cache, self.backend_state)

    @property
    def keys(self) -> torch.Tensor:
        return linear_keys(self.coords, self.spatial_shape)
