"""BatchNorm1d whose training-mode statistics do not depend on the thread count.

torch's CPU batch norm reduces the batch (mean, variance, and in backward the sums of the gradient) with
a parallel reduction whose order follows the number of threads: a training step at 2 threads differed
from the same step at 1 thread from the first BatchNorm on (the point-feature net's, by 2.7e-5 in its
output), and every gradient after it. Here every sum over the batch is taken in a fixed order, so each
output element is computed by the same additions in the same order whatever the threads. Forward and
backward both use it (a custom autograd function: autograd's own backward of a broadcast would reduce
with torch's kernel again).

Where numba works (the kernel switch of the sparse convolutions, ``deltaflow/ops/backend/cpu_kernels.py``:
``DELTAFLOW_CPU_KERNEL=torch`` turns both off), forward and backward are one numba call each: the batch
statistics (or the gradient's two sums) by one pass over the rows in order with a float64 accumulator per
channel, vectorised over the channels, then the elementwise map. Measured against torch's batch norm,
interleaved (``benchmarks/model_speed.py --against``, 2 and 1 threads): a training step of cpu-small 1.01–1.03×
the time, of the leaderboard preset 1.00–1.03×, peak memory the same. Without numba the sums are a fixed
pairwise tree of torch elementwise adds — rows (0, 1), (2, 3), … then the halves again, an odd last row
carried up — whose kernels give every element to one thread (a cpu-small step took 1.22× the time that
way). Either way each sum is the same bits at any thread count; the two paths differ from each other only by
float32 round-off.

Evaluation mode uses the running statistics, an elementwise map: there torch's kernel is already
thread-independent and is kept. Running statistics follow ``nn.BatchNorm1d``'s rules (unbiased variance,
``momentum``, or the cumulative average when it is None); state-dict keys are the same, so checkpoints of
either load into the other.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


_kernels: dict = {}   # name → compiled kernel or None, filled on first use


def _bn_forward_py(x, weight, bias, eps, out, mean, var):
    """out = (x − mean)·invstd·weight + bias over (N, C); mean and biased var by rows in order, float64
    accumulators per channel (the inner loops vectorise over the channels without reordering any channel's
    additions)."""
    n, c = x.shape
    acc = np.zeros(c, np.float64)
    for i in range(n):
        for j in range(c):
            acc[j] += x[i, j]
    mu = np.empty(c, np.float32)
    for j in range(c):
        mu[j] = acc[j] / n
        acc[j] = 0.0
    for i in range(n):
        for j in range(c):
            d = np.float64(x[i, j] - mu[j])
            acc[j] += d * d
    scale = np.empty(c, np.float32)
    for j in range(c):
        v = np.float32(acc[j] / n)
        mean[j] = mu[j]
        var[j] = v
        scale[j] = weight[j] / np.sqrt(v + eps)
    for i in range(n):
        for j in range(c):
            out[i, j] = (x[i, j] - mu[j]) * scale[j] + bias[j]


def _bn_backward_py(grad, x, mean, var, weight, eps, grad_x, grad_w, grad_b):
    """The gradients of ``_bn_forward_py`` (batch statistics): grad_b = Σ g, grad_w = Σ g·x̂,
    grad_x = (g − Σg/N − x̂·Σ(g·x̂)/N)·weight·invstd; sums by rows in order in float64."""
    n, c = x.shape
    invstd = np.empty(c, np.float32)
    for j in range(c):
        invstd[j] = np.float32(1.0) / np.sqrt(var[j] + eps)
    sg = np.zeros(c, np.float64)
    sgx = np.zeros(c, np.float64)
    for i in range(n):
        for j in range(c):
            g = grad[i, j]
            sg[j] += g
            sgx[j] += np.float64(g * ((x[i, j] - mean[j]) * invstd[j]))
    mg = np.empty(c, np.float32)
    mgx = np.empty(c, np.float32)
    scale = np.empty(c, np.float32)
    for j in range(c):
        grad_b[j] = sg[j]
        grad_w[j] = sgx[j]
        mg[j] = sg[j] / n
        mgx[j] = sgx[j] / n
        scale[j] = weight[j] * invstd[j]
    for i in range(n):
        for j in range(c):
            xhat = (x[i, j] - mean[j]) * invstd[j]
            grad_x[i, j] = (grad[i, j] - mg[j] - xhat * mgx[j]) * scale[j]


_SIGNATURES = {
    "forward": ("void(float32[:, ::1], float32[::1], float32[::1], float32, float32[:, ::1], float32[::1], "
                "float32[::1])", _bn_forward_py),
    "backward": ("void(float32[:, ::1], float32[:, ::1], float32[::1], float32[::1], float32[::1], float32, "
                 "float32[:, ::1], float32[::1], float32[::1])", _bn_backward_py),
}


def _kernel(name: str):
    """The compiled kernel, or None where numba is missing, fails, or the torch kernel is asked for."""
    from deltaflow.ops.backend.cpu_kernels import numba_available, requested_cpu_kernel

    if requested_cpu_kernel() != "numba":
        return None
    if name not in _kernels:
        fn = None
        if numba_available():
            try:
                import numba

                signature, py = _SIGNATURES[name]
                fn = numba.njit(signature, cache=True, nogil=True)(py)
            except Exception:   # a numba that cannot build it: the torch path below is the same function
                fn = None
        _kernels[name] = fn
    return _kernels[name]


def tree_sum_rows(x: torch.Tensor) -> torch.Tensor:
    """Sum over dim 0 of (N, C) by a fixed pairwise tree (the same bits at any thread count); (C,)."""
    if x.shape[0] == 0:
        return x.new_zeros(x.shape[1:])
    while x.shape[0] > 1:
        n = x.shape[0]
        half = x[0:n - 1:2] + x[1:n:2]
        x = torch.cat([half, x[n - 1:]]) if n % 2 else half
    return x[0]


def _fast(*tensors) -> bool:
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


class _FixedOrderBatchNorm(torch.autograd.Function):
    """Forward and backward as two numba kernels (statistics and the map in one call each) where numba works,
    else torch with the tree's sums."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps):
        n, c = x.shape
        kernel = _kernel("forward") if _fast(x, weight, bias) else None
        if kernel is not None:
            x = x.contiguous()
            out, mean, var = torch.empty_like(x), x.new_empty(c), x.new_empty(c)
            kernel(x.detach().numpy(), weight.detach().contiguous().numpy(), bias.detach().contiguous().numpy(),
                   float(eps), out.numpy(), mean.numpy(), var.numpy())
        else:
            mean = tree_sum_rows(x) / n
            centred = x - mean
            var = tree_sum_rows(centred * centred) / n      # biased: what normalises the batch
            out = centred * torch.rsqrt(var + eps) * weight + bias
        ctx.eps = eps
        ctx.mark_non_differentiable(mean, var)
        ctx.save_for_backward(x, mean, var, weight)
        return out, mean, var

    @staticmethod
    def backward(ctx, grad_out, _grad_mean, _grad_var):
        x, mean, var, weight = ctx.saved_tensors
        n = x.shape[0]
        kernel = _kernel("backward") if _fast(grad_out, x, weight) else None
        if kernel is not None:
            g = grad_out.contiguous()
            grad_x, grad_w, grad_b = torch.empty_like(x), torch.empty_like(weight), torch.empty_like(weight)
            kernel(g.detach().numpy(), x.detach().numpy(), mean.detach().numpy(), var.detach().numpy(),
                   weight.detach().contiguous().numpy(), float(ctx.eps), grad_x.numpy(), grad_w.numpy(),
                   grad_b.numpy())
            return grad_x, grad_w, grad_b, None
        invstd = torch.rsqrt(var + ctx.eps)
        xhat = (x - mean) * invstd
        sum_g = tree_sum_rows(grad_out)
        sum_gx = tree_sum_rows(grad_out * xhat)
        grad_x = (grad_out - sum_g / n - xhat * (sum_gx / n)) * (invstd * weight)
        return grad_x, sum_gx, sum_g, None


class FixedOrderBatchNorm1d(nn.BatchNorm1d):
    """``nn.BatchNorm1d`` on (N, C) inputs with thread-independent training statistics (module doc)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        use_batch = self.training or not self.track_running_stats
        if not use_batch or x.dim() != 2 or x.device.type != "cpu":
            # eval (running statistics: elementwise), other layouts, or an accelerator: torch's own kernel
            return super().forward(x)
        n = x.shape[0]
        if n <= 1:
            raise ValueError(f"Expected more than 1 value per channel when training, got input size {tuple(x.shape)}")
        if self.affine:
            weight, bias = self.weight, self.bias
        else:   # no parameters: the identity affine map (its gradients are dropped)
            weight, bias = x.new_ones(x.shape[1]), x.new_zeros(x.shape[1])
        out, mean, var = _FixedOrderBatchNorm.apply(x, weight, bias, self.eps)
        if self.training and self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = (1.0 / float(self.num_batches_tracked)) if self.momentum is None else self.momentum
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / (n - 1)), alpha=m)
        return out
