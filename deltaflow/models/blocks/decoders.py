"""Point decoders of ΔFlow (SPEC §2.7): voxel feature gathered at each point + its point feature → residual flow."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d


class MLPDecoder(nn.Module):
    """Reference default: [V2P, F] → Linear(32→32) → BN → ReLU → Linear(32→3). Names as ``Point_head``."""

    def __init__(self, voxel_dim: int = 16, point_dim: int = 16, hidden: int = 32):
        super().__init__()
        self.PPmodel_flow = nn.Sequential(
            nn.Linear(voxel_dim + point_dim, hidden), FixedOrderBatchNorm1d(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, 3),
        )

    def forward(self, voxel_feats: torch.Tensor, point_feats: torch.Tensor) -> torch.Tensor:
        return self.PPmodel_flow(torch.cat([voxel_feats, point_feats], dim=1))


class ConvGRU(nn.Module):
    """GRU cell with 1×1 convolutions (weights kept as Conv1d for checkpoint compatibility)."""

    def __init__(self, input_dim: int, hidden_dim: int):
        super().__init__()
        self.convz = nn.Conv1d(hidden_dim + input_dim, hidden_dim, 1)
        self.convr = nn.Conv1d(hidden_dim + input_dim, hidden_dim, 1)
        self.convq = nn.Conv1d(hidden_dim + input_dim, hidden_dim, 1)

    @staticmethod
    def _pointwise(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, conv.weight.squeeze(-1), conv.bias)  # a 1×1 conv over points is a linear map

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self._pointwise(self.convz, hx))
        r = torch.sigmoid(self._pointwise(self.convr, hx))
        q = torch.tanh(self._pointwise(self.convq, torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q


class GRUDecoder(nn.Module):
    """Paper App. A: h₀ = V2P, input = point feature, ``num_iters`` GRU updates, then
    Linear(32→32) → BN → GELU → Linear(32→3) on [h, F]."""

    def __init__(self, voxel_dim: int = 16, point_dim: int = 16, hidden: int = 32, num_iters: int = 1):
        super().__init__()
        self.gru = ConvGRU(input_dim=point_dim, hidden_dim=voxel_dim)
        self.decoder = nn.Sequential(
            nn.Linear(voxel_dim + point_dim, hidden), FixedOrderBatchNorm1d(hidden), nn.GELU(), nn.Linear(hidden, 3),
        )
        self.num_iters = num_iters

    def forward(self, voxel_feats: torch.Tensor, point_feats: torch.Tensor) -> torch.Tensor:
        h = voxel_feats
        for _ in range(self.num_iters):
            h = self.gru(h, point_feats)
        return self.decoder(torch.cat([h, point_feats], dim=1))
