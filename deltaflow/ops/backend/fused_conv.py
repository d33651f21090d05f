"""Sparse convolution on the CPU with the fused gather–GEMM–scatter kernel (deltaflow/ops/backend/cpu_kernels.py).

Per block of 128 output rows and per kernel offset, the kernel reads each pair's input row, multiplies it
by the offset's weights in a 4-pair × 16-channel register tile and adds the product to the output row,
which stays in cache for the whole block: the gathered rows and the products never make a trip through
memory (the torch path writes and reads both once per offset group). The pairs are laid out once per
kernel map and direction (``BlockLayout``), then reused by every conv of that level, forward and backward.

Measured on this project's 2-core AMD EPYC host (level-1 submanifold conv of the real AV2 frame, 26k
sites, 260k pairs; ms, 1 thread / 2 threads), torch path → fused kernel:
16 channels 20.8 / 17.5 → 6.5 / 3.9, 32 channels 45.6 / 32.7 → 20.4 / 10.2, 64 channels 122 / 82 → 75 / 40.
At 16–64 channels the torch path is memory-bound (a 233k × 16 GEMM streams 30 MB at ~6 GB/s and reaches
25 GFLOP/s where the same GEMM in cache reaches 45). Tried and not taken:
- the same kernel with the tile as a loop or an accumulator array: LLVM unrolls the 16-trip loop before
  vectorising and leaves scalar code (3.3–4 GFLOP/s), or keeps the accumulators in memory (1.2–1.5× the
  torch path at 16–32 channels, slower at 64);
- numba's own parallel loops (``prange``): its OpenMP layer is a second libgomp whose pool spins beside
  torch's, and it did not scale at 16–32 channels; Python threads over block ranges (the kernel releases
  the GIL) scale alone but not right after a torch op, whose idle OpenMP threads spin on the other core
  (16 channels: 5.0 ms on 1 and on 2 threads). Taken: the block ranges on torch's own OpenMP team
  (cpu_kernels.py: 2.6 ms on 2 threads there), Python threads as the fallback;
- smaller torch-path groups (128 KB–8 MB of products): within noise;
- dense im2col per site (one GEMM over 27·C_in): 2.7× the arithmetic here (10.0 of 27 neighbours) and
  2.7× the gathered rows, no faster at 16 channels.
The weight gradient is a kernel of its own (``weight_grad``): per offset, tiles of 4 × 16 weight entries
summed over blocks of 256 pairs whose rows stay in cache; the torch path gathers both rows of every pair
and runs one GEMM per offset, which stays the faster one from C_in · C_out > 64² (MKL runs that long-
inner-dimension GEMM near its roof; the kernel reached 20 GFLOP/s a thread at 64²). Each part of a
backward (input gradient, weight gradient) takes the path that pays for its shape.

Whole model against the pure-PyTorch build (845fcd8), interleaved in one run of
``benchmarks/model_speed.py --against 845fcd8`` (new/old time, best rounds; 2 threads / 1 thread):
leaderboard-preset forward 0.68 / 0.72 (2 frames), 0.59 / 0.65 (5), 0.56 / 0.70 (10), 0.73 / 0.69 (15);
training step (forward, backward, Adam, 5 frames) cpu-small 0.67 / 0.66, leaderboard 0.73 / 0.80. The
rest of a step is now mostly MKL GEMMs of the wide layers (the arithmetic: 27.7 GFLOP a leaderboard
forward against a 65 GFLOP/s dense roof on this host), kernel maps and BatchNorm.
"""
from __future__ import annotations

import numpy as np
import torch

from deltaflow.ops.backend import cpu_kernels

BLOCK_ROWS = 128   # output rows per block: a block's output rows stay in L1/L2 while its pairs stream by


class BlockLayout:
    """The pairs of one map ordered by (output block, offset): for block b and offset k,
    ``seg[b·K + k] : seg[b·K + k + 1]`` index ``ins`` / ``outs``. Built from the pairs offset by offset
    (``PairPlan.offset_major``: the centre offset has none, its term is one GEMM)."""

    def __init__(self, ins: np.ndarray, outs: np.ndarray, kseg: np.ndarray, n_out: int):
        nblocks = max(1, -(-n_out // BLOCK_ROWS))
        self.ins, self.outs, counts = cpu_kernels.block_layout(ins, outs, kseg, BLOCK_ROWS, nblocks)
        self.seg = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.block_pairs = counts.reshape(nblocks, kseg.shape[0] - 1).sum(axis=1)

    @property
    def num_pairs(self) -> int:
        return int(self.ins.shape[0])


def fused_products(feats: torch.Tensor, wk: torch.Tensor, layout: BlockLayout, n_out: int,
                   centre: int) -> torch.Tensor:
    """``out = feats @ W_centre + Σ_pairs`` (no autograd): the centre term as one GEMM, then the kernel."""
    feats = feats.contiguous()
    out = feats @ wk[centre] if centre >= 0 else feats.new_zeros((n_out, wk.shape[2]))
    if layout.num_pairs:
        out = out.contiguous()
        cpu_kernels.run_scatter_conv(feats.numpy(), wk.contiguous().numpy(), layout.ins, layout.outs, layout.seg,
                                     layout.block_pairs, out.numpy())
    return out


class FusedConv(torch.autograd.Function):
    """The sparse conv of a ``PairPlan`` with the fused kernel forward; backward runs the same kernel over
    the transposed layout and ``W_kᵀ`` for the input gradient and the weight-gradient kernel, each where
    its shape pays, else the torch path's part (``PairPlan.torch_backward``). Only the input and the
    weights are saved, as on the torch path."""

    @staticmethod
    def forward(ctx, feats, wk, plan):
        ctx.save_for_backward(feats, wk)
        ctx.plan = plan
        return fused_products(feats, wk, plan.layout(), plan.n_out, plan.centre)

    @staticmethod
    def backward(ctx, grad_out):
        feats, wk = ctx.saved_tensors
        plan = ctx.plan
        grad_out = grad_out.contiguous()
        kvol, c_in, c_out = wk.shape
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        # The input gradient is a conv C_out → C_in over the transposed pairs: fused where that shape pays.
        fuse_x = need_x and cpu_kernels.use_fused(grad_out, kvol, c_out, c_in)
        fuse_w = need_w and c_in * c_out <= cpu_kernels.FUSED_WEIGHT_GRAD_MAX
        grad_feats, grad_w = plan.torch_backward(feats, wk, grad_out, need_x and not fuse_x, need_w and not fuse_w)
        if fuse_x:
            grad_feats = fused_products(grad_out, wk.transpose(1, 2), plan.layout_transposed(), plan.n_in,
                                        plan.centre)
        if fuse_w:
            gw = torch.zeros((kvol, c_in, c_out), dtype=wk.dtype)
            if plan.centre >= 0:
                gw[plan.centre] = feats.T @ grad_out
            ins, outs, kseg = plan.offset_major()
            if ins.shape[0]:
                cpu_kernels.run_weight_grad(feats.contiguous().numpy(), grad_out.numpy(), ins, outs, kseg, gw.numpy())
            grad_w = gw
        return grad_feats, grad_w, None
