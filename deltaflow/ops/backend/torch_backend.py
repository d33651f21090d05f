"""Pure-PyTorch sparse convolution: per kernel offset, gather input rows, one GEMM, scatter-add.

Weights use spconv's layout ``[C_out, k_0, …, k_{D−1}, C_in]`` so published checkpoints load as they
are. Semantics (checked against spconv in tests): submanifold conv is a centred cross-correlation,
``out(p) = Σ_k W_k · in(p + k − centre)``; a strided conv with kernel = stride sends ``in(p)`` to
``out(⌊p/s⌋)`` through ``W_{p mod s}``; its inverse sends ``in(o)`` back to every fine site p with
``⌊p/s⌋ = o`` through ``W_{p mod s}``; a padded strided conv (kernel K, stride s, padding p) is spconv's
``out(o) = Σ_k W_k · in(o·s − p + k)``, and its inverse sends ``in(o)`` back through the same pairs and
``W_k``. A 1×1×1 conv multiplies by ``weight.view(C_in, C_out)`` — a
reshape, not a transpose — exactly as spconv does.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from deltaflow.ops.backend.cpu_kernels import use_fused
from deltaflow.ops.backend.fused_conv import BlockLayout, FusedConv, fused_products
from deltaflow.ops.backend.kernel_maps import down_map, inverse_map, subm_map
from deltaflow.ops.scatter import sum_matrix
from deltaflow.ops.sparse_tensor import SparseTensor


# Pairs per chunk: the gathered rows and products of a chunk stay far below glibc's 32 MB mmap
# threshold at the channel counts of these networks, so their buffers are reused from the heap instead
# of being page-faulted in anew by every conv (which made one whole-map buffer slower than index_add_).
PAIRS_PER_CHUNK = 65536
# Inference products buffer per group of offsets: small enough to come from the heap's free lists (no
# page faults) and to keep peak memory at today's, large enough for few parallel regions per conv.
INFERENCE_PRODUCT_BYTES = 2 << 20


class _Chunk:
    """Consecutive kernel offsets of a map: their pairs (offset-major) and CSR sum matrices."""

    def __init__(self, offsets, in_idx, out_idx, n_in: int, n_out: int):
        self.offsets = offsets
        self.sizes = [int(in_idx[k].numel()) for k in offsets]
        self.gather_rows = torch.cat([in_idx[k] for k in offsets])
        self.scatter_rows = torch.cat([out_idx[k] for k in offsets])
        self.n_in, self.n_out = n_in, n_out
        self._matrices: dict = {}

    def to_out(self, dtype: torch.dtype) -> torch.Tensor:
        """(n_out × P) CSR: sums each pair's product into its output row."""
        if ("out", dtype) not in self._matrices:
            self._matrices["out", dtype] = sum_matrix(self.scatter_rows, self.n_out, dtype=dtype)
        return self._matrices["out", dtype]

    def to_in(self, dtype: torch.dtype) -> torch.Tensor:
        """(n_in × P) CSR: sums each pair's input gradient into its input row."""
        if ("in", dtype) not in self._matrices:
            self._matrices["in", dtype] = sum_matrix(self.gather_rows, self.n_in, dtype=dtype)
        return self._matrices["in", dtype]

    def per_offset_mm(self, rows: torch.Tensor, wk: torch.Tensor, transpose: bool = False) -> torch.Tensor:
        """(P, C') with block k = ``rows_k @ W_k`` (``W_kᵀ`` with ``transpose``)."""
        out = rows.new_empty((rows.shape[0], wk.shape[1] if transpose else wk.shape[2]))
        start = 0
        for k, n in zip(self.offsets, self.sizes):
            torch.mm(rows[start:start + n], wk[k].T if transpose else wk[k], out=out[start:start + n])
            start += n
        return out


class PairPlan:
    """The pairs of one kernel map laid out for few, large operations: the non-centre offsets in
    chunks of about ``PAIRS_PER_CHUNK`` pairs, each with its pairs' input and output rows and two CSR
    sum matrices (pairs → output rows for the forward, pairs → input rows for the input gradient);
    for the fused CPU kernel, the pairs by output block (``layout``) and by input block
    (``layout_transposed``). Each is built on first use, then shared by every conv of that level."""

    def __init__(self, in_idx, out_idx, n_in: int, n_out: int, centre: int = -1):
        self.n_in, self.n_out, self.centre = n_in, n_out, centre
        self.in_idx, self.out_idx = in_idx, out_idx
        self._chunks: list[_Chunk] | None = None
        self._layouts: dict[str, object] = {}

    @property
    def chunks(self) -> list[_Chunk]:
        if self._chunks is None:
            self._chunks = []
            group, pairs = [], 0
            for k, i in enumerate(self.in_idx):
                if k == self.centre or not i.numel():
                    continue
                group.append(k)
                pairs += int(i.numel())
                if pairs >= PAIRS_PER_CHUNK:
                    self._chunks.append(_Chunk(group, self.in_idx, self.out_idx, self.n_in, self.n_out))
                    group, pairs = [], 0
            if group:
                self._chunks.append(_Chunk(group, self.in_idx, self.out_idx, self.n_in, self.n_out))
        return self._chunks

    def torch_backward(self, feats, wk, grad_out, need_x: bool, need_w: bool):
        """The torch path's gradients over this plan: per chunk, one gather of the pairs' output
        gradients (and, for the weights, of their inputs), a GEMM per offset, and for the input
        gradient one CSR product that sums the pairs into their input rows. (None where not needed.)"""
        centre = self.centre
        grad_feats = grad_w = None
        if need_x:
            grad_feats = grad_out @ wk[centre].T if centre >= 0 else torch.zeros_like(feats)
        if need_w:
            grad_w = torch.zeros(wk.shape, dtype=wk.dtype, device=wk.device)
            if centre >= 0:
                grad_w[centre] = feats.T @ grad_out
        if not (need_x or need_w):
            return grad_feats, grad_w
        for chunk in self.chunks:
            g = grad_out.index_select(0, chunk.scatter_rows)
            if need_w:
                x = feats.index_select(0, chunk.gather_rows)
                start = 0
                for k, n in zip(chunk.offsets, chunk.sizes):
                    torch.mm(x[start:start + n].T, g[start:start + n], out=grad_w[k])
                    start += n
            if need_x:
                grad_feats += chunk.to_in(feats.dtype) @ chunk.per_offset_mm(g, wk, transpose=True)
        return grad_feats, grad_w

    def layout(self):
        """Pairs by output block, for the fused kernel's forward."""
        if "forward" not in self._layouts:
            ins, outs, kseg = self.offset_major()
            self._layouts["forward"] = BlockLayout(ins, outs, kseg, self.n_out)
        return self._layouts["forward"]

    def offset_major(self):
        """(ins, outs) int32 of the non-centre pairs offset by offset, and ``kseg`` (K + 1): offset k's
        pairs are ``kseg[k] : kseg[k + 1]`` (the fused kernel's weight gradient and its block layouts)."""
        if "offsets" not in self._layouts:
            sizes = [0 if k == self.centre else int(i.numel()) for k, i in enumerate(self.in_idx)]
            keep = [k for k, n in enumerate(sizes) if n]
            empty = torch.empty(0, dtype=torch.int64)
            ins = torch.cat([self.in_idx[k] for k in keep]) if keep else empty
            outs = torch.cat([self.out_idx[k] for k in keep]) if keep else empty
            kseg = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
            self._layouts["offsets"] = (ins.to(torch.int32).numpy(), outs.to(torch.int32).numpy(), kseg)
        return self._layouts["offsets"]

    def layout_transposed(self):
        """Pairs by input block, for the fused kernel's input gradient."""
        if "transposed" not in self._layouts:
            ins, outs, kseg = self.offset_major()
            self._layouts["transposed"] = BlockLayout(outs, ins, kseg, self.n_in)
        return self._layouts["transposed"]


class _PlannedConv(torch.autograd.Function):
    """``out[o] += in[i] @ W_k`` over the pairs (i, o) of every kernel offset k, plus the dense centre
    term ``in @ W_c`` of a submanifold kernel (its pairs are the identity).

    Training forward, per chunk of offsets: one gather of the pairs' input rows, one GEMM per offset, one
    sparse-dense product that sums the products into their output rows (instead of an ``index_add_``
    per offset: fewer, larger, row-parallel operations, deterministic at any thread count). Only the
    input, the weights and the plan are kept for backward, which gathers again, so training memory
    stays close to inference memory.
    """

    @staticmethod
    def forward(ctx, feats, wk, plan: PairPlan):
        centre = plan.centre
        out = feats @ wk[centre] if centre >= 0 else feats.new_zeros((plan.n_out, wk.shape[2]))
        for chunk in plan.chunks:
            products = chunk.per_offset_mm(feats.index_select(0, chunk.gather_rows), wk)
            out += chunk.to_out(feats.dtype) @ products
        ctx.save_for_backward(feats, wk)
        ctx.plan = plan
        return out

    @staticmethod
    def backward(ctx, grad_out):
        feats, wk = ctx.saved_tensors
        grad_feats, grad_w = ctx.plan.torch_backward(feats, wk, grad_out.contiguous(), ctx.needs_input_grad[0],
                                                     ctx.needs_input_grad[1])
        return grad_feats, grad_w, None


def gather_gemm_scatter(feats, wk, in_idx, out_idx, n_out: int, centre: int = -1) -> torch.Tensor:
    """Sparse conv over explicit pairs (builds their plan; the backend reuses cached plans)."""
    return planned_conv(feats, wk, PairPlan(in_idx, out_idx, feats.shape[0], n_out, centre))


def planned_conv(feats, wk, plan: PairPlan) -> torch.Tensor:
    """The fused CPU kernel where it runs (float32 on the CPU with numba, deltaflow/ops/backend/cpu_kernels.py),
    else chunked products with autograd when training, offset-by-offset streaming otherwise."""
    training = torch.is_grad_enabled() and (feats.requires_grad or wk.requires_grad)
    if use_fused(feats, wk.shape[0], wk.shape[1], wk.shape[2]):
        if training:
            return FusedConv.apply(feats, wk, plan)
        return fused_products(feats, wk, plan.layout(), plan.n_out, plan.centre)
    if training:
        return _PlannedConv.apply(feats, wk, plan)
    return _streamed_conv(feats, wk, plan)


def _streamed_conv(feats, wk, plan: PairPlan) -> torch.Tensor:
    """Inference, per group of consecutive offsets whose products fit ``INFERENCE_PRODUCT_BYTES``: one
    gather of the pairs' input rows, one GEMM per offset into one products buffer, one ``index_add_`` of
    all of them. ``index_add_`` adds its rows in index order, and the pairs are offset-major, so every
    output row sums the same terms in the same order as one ``index_add_`` per offset did — the same
    bits — with a third of the parallel regions (each one a barrier that a busy machine stretches)."""
    centre = plan.centre
    out = feats @ wk[centre] if centre >= 0 else feats.new_zeros((plan.n_out, wk.shape[2]))
    max_pairs = max(1, INFERENCE_PRODUCT_BYTES // (feats.element_size() * wk.shape[2]))
    for chunk in plan.chunks:
        start = 0
        for group in _offset_groups(chunk.sizes, max_pairs):
            n = sum(chunk.sizes[g] for g in group)
            rows = slice(start, start + n)
            products = feats.new_empty((n, wk.shape[2]))
            at = 0
            gathered = feats.index_select(0, chunk.gather_rows[rows])
            for g in group:
                m = chunk.sizes[g]
                torch.mm(gathered[at:at + m], wk[chunk.offsets[g]], out=products[at:at + m])
                at += m
            out.index_add_(0, chunk.scatter_rows[rows], products)
            start += n
    return out


def _offset_groups(sizes: list[int], max_pairs: int) -> list[list[int]]:
    """Consecutive offset positions grouped so that each group holds at most ``max_pairs`` pairs (an
    offset larger than that is a group of its own)."""
    groups, current, pairs = [], [], 0
    for i, n in enumerate(sizes):
        if current and pairs + n > max_pairs:
            groups.append(current)
            current, pairs = [], 0
        current.append(i)
        pairs += n
    if current:
        groups.append(current)
    return groups


def _plan(x: SparseTensor, key: tuple, in_idx, out_idx, n_in: int, n_out: int, centre: int = -1) -> PairPlan:
    key = ("plan",) + key
    if key not in x.cache.maps:
        x.cache.maps[key] = PairPlan(in_idx, out_idx, n_in, n_out, centre)
    return x.cache.maps[key]


def _per_offset(weight: torch.Tensor) -> torch.Tensor:
    """[C_out, *K, C_in] → [K_vol, C_in, C_out]."""
    c_out, c_in = weight.shape[0], weight.shape[-1]
    kvol = math.prod(weight.shape[1:-1])
    return weight.reshape(c_out, kvol, c_in).permute(1, 2, 0)


class TorchBackend:
    name = "torch"

    def subm_conv(self, module, x: SparseTensor) -> SparseTensor:
        w, ks = module.weight, module.kernel_size
        feats = x.features
        if math.prod(ks) == 1:
            out = feats @ w.reshape(w.shape[-1], w.shape[0])
            x.cache.pair_log.append((feats.shape[0], w.shape[-1], w.shape[0]))
        else:
            m = subm_map(x, ks)
            n = feats.shape[0]
            plan = _plan(x, ("subm", x.level, tuple(ks)), m.in_idx, m.out_idx, n, n, m.center)
            out = planned_conv(feats, _per_offset(w), plan)
            x.cache.pair_log.append((m.num_pairs(), w.shape[-1], w.shape[0]))
        if module.bias is not None:
            out = out + module.bias
        return x.replace_features(out)

    def strided_conv(self, module, x: SparseTensor) -> SparseTensor:
        w = module.weight
        padding = getattr(module, "padding", None)
        m = down_map(x, module.kernel_size, module.stride, padding)
        n_in, n_out = x.features.shape[0], m.out_coords.shape[0]
        extra = (tuple(module.stride), tuple(padding)) if padding is not None and any(padding) else ()
        plan = _plan(x, ("down", x.level, tuple(module.kernel_size)) + extra, m.in_idx, m.out_idx, n_in, n_out)
        out = planned_conv(x.features, _per_offset(w), plan)
        x.cache.pair_log.append((m.num_pairs(), w.shape[-1], w.shape[0]))
        if module.bias is not None:
            out = out + module.bias
        level = tuple(l * s for l, s in zip(x.level, module.stride))
        return SparseTensor(out, m.out_coords, m.out_shape, x.batch_size, level, x.cache)

    def inverse_conv(self, module, x: SparseTensor) -> SparseTensor:
        w = module.weight
        m = inverse_map(x, module.kernel_size)
        # Reversed pairs: coarse rows feed the fine rows they came from.
        n_in, n_out = x.features.shape[0], m.in_coords.shape[0]
        plan = _plan(x, ("up", x.level, tuple(module.kernel_size)), m.out_idx, m.in_idx, n_in, n_out)
        out = planned_conv(x.features, _per_offset(w), plan)
        x.cache.pair_log.append((m.num_pairs(), w.shape[-1], w.shape[0]))
        if module.bias is not None:
            out = out + module.bias
        return SparseTensor(out, m.in_coords, m.in_shape, x.batch_size, m.in_level, x.cache)
