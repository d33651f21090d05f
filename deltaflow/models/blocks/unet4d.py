"""Flow4D's 4D sparse backbone (Kim et al., "Flow4D: Leveraging 4D Voxel Network for LiDAR Scene Flow
Estimation", RA-L 2025), with the reference's module names so its checkpoints load.

Sites are ``[b, x, y, z, t]``: every frame's voxels on one space-time grid (t = 0 oldest … F−1 = P_t).
A spatio-temporal decomposition block (STDB) runs a spatial SubM conv k(3,3,3,1) and a temporal SubM
conv k(1,1,1,3) in parallel, each → BN → LeakyReLU, and fuses [spatial, temporal, input] with a 1×1
conv → BN → LeakyReLU; twice. The U-Net pools space only — (2,2,2,1) three times, then (2,2,1,1) —
so the time axis keeps all F frames at every level; inverse convs return to exactly the finer sites.
"""
from __future__ import annotations

import torch
from torch import nn

from deltaflow.ops.batch_norm import FixedOrderBatchNorm1d
from deltaflow.ops.sparse_conv import InverseConv, StridedConv, SubMConv
from deltaflow.ops.sparse_tensor import SparseTensor

SPATIAL_KERNEL = (3, 3, 3, 1)
TEMPORAL_KERNEL = (1, 1, 1, 3)
POINTWISE_KERNEL = (1, 1, 1, 1)
POOL_XYZ = (2, 2, 2, 1)
POOL_XY = (2, 2, 1, 1)


class SpatioTemporalBlock(nn.Module):
    """Reference ``SpatioTemporal_Decomposition_Block``: two (spatial ∥ temporal → 1×1 fusion) stages and an
    optional strided pooling conv (then ``forward`` returns ``(pooled, unpooled)``, the latter the skip)."""

    def __init__(self, channels_in: int, channels_mid: int, channels_out: int, pool: tuple[int, ...] | None = None):
        super().__init__()
        self.act = nn.LeakyReLU()
        self.spatial_conv_1 = SubMConv(channels_in, channels_mid, SPATIAL_KERNEL, ndim=4)
        self.bn_s_1 = FixedOrderBatchNorm1d(channels_mid)
        self.temporal_conv_1 = SubMConv(channels_in, channels_mid, TEMPORAL_KERNEL, ndim=4)
        self.bn_t_1 = FixedOrderBatchNorm1d(channels_mid)
        self.fusion_conv_1 = SubMConv(2 * channels_mid + channels_in, channels_mid, POINTWISE_KERNEL, ndim=4)
        self.bn_fusion_1 = FixedOrderBatchNorm1d(channels_mid)
        self.spatial_conv_2 = SubMConv(channels_mid, channels_mid, SPATIAL_KERNEL, ndim=4)
        self.bn_s_2 = FixedOrderBatchNorm1d(channels_mid)
        self.temporal_conv_2 = SubMConv(channels_mid, channels_mid, TEMPORAL_KERNEL, ndim=4)
        self.bn_t_2 = FixedOrderBatchNorm1d(channels_mid)
        self.fusion_conv_2 = SubMConv(3 * channels_mid, channels_out, POINTWISE_KERNEL, ndim=4)
        self.bn_fusion_2 = FixedOrderBatchNorm1d(channels_out)
        self.pool = StridedConv(channels_out, channels_out, pool, pool, ndim=4) if pool is not None else None
        for m in self.modules():  # the reference's explicit BN init (= PyTorch's default)
            if isinstance(m, nn.BatchNorm1d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _branch(self, conv: SubMConv, bn: nn.BatchNorm1d, x: SparseTensor) -> torch.Tensor:
        return self.act(bn(conv(x).features))

    def _stage(self, x: SparseTensor, spatial, bn_s, temporal, bn_t, fusion, bn_f) -> SparseTensor:
        # Concatenation order [spatial, temporal, input] fixes the fusion weights' input rows.
        cat = torch.cat([self._branch(spatial, bn_s, x), self._branch(temporal, bn_t, x), x.features], dim=1)
        fused = fusion(x.replace_features(cat))
        return fused.replace_features(self.act(bn_f(fused.features)))

    def forward(self, x: SparseTensor):
        y = self._stage(x, self.spatial_conv_1, self.bn_s_1, self.temporal_conv_1, self.bn_t_1,
                        self.fusion_conv_1, self.bn_fusion_1)
        y = self._stage(y, self.spatial_conv_2, self.bn_s_2, self.temporal_conv_2, self.bn_t_2,
                        self.fusion_conv_2, self.bn_fusion_2)
        if self.pool is None:
            return y
        return self.pool(y), y


def _concat(up: SparseTensor, skip: SparseTensor) -> SparseTensor:
    # The inverse conv returns exactly the skip level's sites, in the same row order.
    return up.replace_features(torch.cat([up.features, skip.features], dim=1))


class Network4D(nn.Module):
    """Reference ``Network_4D`` (default ``model_size`` 16: 4,601,664 parameters)."""

    def __init__(self, channels_in: int = 16, channels_out: int = 16, model_size: int = 16):
        super().__init__()
        m = model_size
        Block = SpatioTemporalBlock
        self.STDB_1_1_1 = Block(channels_in, m, m)
        self.STDB_1_1_2 = Block(m, m, 2 * m, pool=POOL_XYZ)
        self.STDB_2_1_1 = Block(2 * m, 2 * m, 2 * m)
        self.STDB_2_1_2 = Block(2 * m, 2 * m, 4 * m, pool=POOL_XYZ)
        self.STDB_3_1_1 = Block(4 * m, 4 * m, 4 * m)
        self.STDB_3_1_2 = Block(4 * m, 4 * m, 4 * m, pool=POOL_XYZ)
        self.STDB_4_1_1 = Block(4 * m, 4 * m, 4 * m)
        self.STDB_4_1_2 = Block(4 * m, 4 * m, 4 * m, pool=POOL_XY)   # z is already 4 cells: pool x, y only
        self.STDB_5_1_1 = Block(4 * m, 4 * m, 4 * m)
        self.STDB_5_1_2 = Block(4 * m, 4 * m, 4 * m)
        self.up_subm_5 = InverseConv(4 * m, 4 * m, POOL_XY, ndim=4)
        self.STDB_4_2_1 = Block(8 * m, 8 * m, 4 * m)
        self.up_subm_4 = InverseConv(4 * m, 4 * m, POOL_XYZ, ndim=4)
        self.STDB_3_2_1 = Block(8 * m, 8 * m, 4 * m)
        self.up_subm_3 = InverseConv(4 * m, 4 * m, POOL_XYZ, ndim=4)
        self.STDB_2_2_1 = Block(8 * m, 4 * m, 4 * m)
        self.up_subm_2 = InverseConv(4 * m, 2 * m, POOL_XYZ, ndim=4)
        self.STDB_1_2_1 = Block(4 * m, 2 * m, channels_out)
        self.out_channels = channels_out

    def forward(self, x: SparseTensor) -> SparseTensor:
        down2, skip1 = self.STDB_1_1_2(self.STDB_1_1_1(x))
        down3, skip2 = self.STDB_2_1_2(self.STDB_2_1_1(down2))
        down4, skip3 = self.STDB_3_1_2(self.STDB_3_1_1(down3))
        down5, skip4 = self.STDB_4_1_2(self.STDB_4_1_1(down4))
        y = self.STDB_5_1_2(self.STDB_5_1_1(down5))
        y = self.STDB_4_2_1(_concat(self.up_subm_5(y), skip4))
        y = self.STDB_3_2_1(_concat(self.up_subm_4(y), skip3))
        y = self.STDB_2_2_1(_concat(self.up_subm_3(y), skip2))
        return self.STDB_1_2_1(_concat(self.up_subm_2(y), skip1))
