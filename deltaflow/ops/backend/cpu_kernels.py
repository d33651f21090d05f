"""Which CPU kernel runs the sparse convolutions, and running it on the threads the thread policy allows.

- ``numba``: the fused gather–GEMM–scatter of ``_fused_kernels.py`` compiled by numba (a wheel: no
  compiler at install or at run). Compiled on first use (about 10 s) and cached on disk beside its
  source (or in numba's user cache), so later processes load it in well under a second.
- ``torch``: the pure-PyTorch path of ``torch_backend.py`` (gather, per-offset GEMM, scatter). Used
  when numba is not importable, for other dtypes than float32, off the CPU, and where
  ``DELTAFLOW_CPU_KERNEL=torch`` (or :func:`set_cpu_kernel`) asks for it.

numba's own threading layer is not used: a kernel call is split into contiguous ranges of output
blocks run by Python threads (the kernels release the GIL), as many as torch's current thread count —
which is what the thread policy set for this step — so a busy machine is handled by one policy and no
second thread pool spins beside torch's. Each block is computed whole by one thread, so results are the
same bits at any thread count.
"""
from __future__ import annotations

import contextlib
import importlib.util
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

CPU_KERNELS = ("numba", "torch")
_forced: str | None = None
_lock = threading.Lock()
_compiled: dict[str, object] = {}
_failure: str | None = None
_pool: ThreadPoolExecutor | None = None


def set_cpu_kernel(name: str | None) -> None:
    """Force the CPU kernel for later calls (None: numba where it works, else torch)."""
    global _forced
    if name is not None and name not in CPU_KERNELS:
        raise ValueError(f"unknown CPU kernel {name!r}; choose one of {CPU_KERNELS}")
    _forced = name


@contextlib.contextmanager
def using_cpu_kernel(name: str | None):
    previous = _forced
    set_cpu_kernel(name)
    try:
        yield
    finally:
        set_cpu_kernel(previous)


def requested_cpu_kernel() -> str:
    name = _forced or os.environ.get("DELTAFLOW_CPU_KERNEL") or "numba"
    if name not in CPU_KERNELS:
        raise ValueError(f"DELTAFLOW_CPU_KERNEL={name!r}; choose one of {CPU_KERNELS}")
    return name


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def fused_pays(kernel_volume: int, c_in: int, c_out: int) -> bool:
    """Whether the fused kernel beats the torch path for this conv shape. Measured per layer of the
    leaderboard preset on the real AV2 frame (2 threads, fused / torch time): 27-offset convs 0.28 (16→16)
    to 0.63 (128→128) and 0.80 (384→128), but 0.99 (128→256) and 1.10 (256→256); 8-offset (stride-2 and
    inverse) convs 0.63–0.92 up to 64 input channels, 1.36–2.1 from 128 on. Wide GEMMs keep MKL near
    its roof, and then the gathers are a small part of the torch path."""
    if c_out >= 256:
        return False
    return not (kernel_volume <= 8 and c_in >= 128)


def use_fused(tensor: torch.Tensor, kernel_volume: int, c_in: int, c_out: int) -> bool:
    """Whether a conv on ``tensor`` runs the fused kernel: float32 on the CPU, numba requested and
    working, and a shape where it pays (``fused_pays``)."""
    if tensor.device.type != "cpu" or tensor.dtype != torch.float32 or requested_cpu_kernel() != "numba":
        return False
    if not fused_pays(kernel_volume, c_in, c_out):
        return False
    return all(_kernel(name) is not None for name in SIGNATURES)


def cpu_kernel_name() -> str:
    """The kernel float32 CPU convs run now, for ``deltaflow info`` (compiles it if it is not yet)."""
    requested = requested_cpu_kernel()
    if requested == "torch":
        return "torch (pure PyTorch gather–GEMM–scatter; chosen by DELTAFLOW_CPU_KERNEL or set_cpu_kernel)"
    if _kernel("scatter_conv") is None:
        return f"torch (pure PyTorch gather–GEMM–scatter; numba kernel unavailable: {_failure})"
    import numba

    return f"numba {numba.__version__} (fused gather–GEMM–scatter, register-tiled 4×16)"


def _kernel(name: str):
    """The compiled kernel, or None (``_failure`` says why) where numba is missing or fails to compile."""
    global _failure
    if name in _compiled:
        return _compiled[name]
    with _lock:
        if name in _compiled:
            return _compiled[name]
        if not numba_available():
            _failure = "numba is not installed (pip install numba)"
            _compiled[name] = None
            return None
        try:
            _compiled[name] = _compile(name)
        except Exception as exc:  # a numba/LLVM that cannot build it: the torch path still works
            _failure = f"numba could not compile it ({type(exc).__name__}: {exc})"
            _compiled[name] = None
        return _compiled[name]


SIGNATURES = {
    "scatter_conv": "void(float32[:, ::1], float32[:, :, ::1], float32[:, :, :, ::1], int32[::1], int32[::1], "
                    "int64[::1], int64, int64, float32[:, ::1])",
    "weight_grad": "void(float32[:, ::1], float32[:, :, ::1], float32[:, ::1], int32[::1], int32[::1], int64[::1], "
                   "int64, int64, int64, float32[:, :, ::1])",
    "block_layout": "void(int64[::1], int64[::1], int64[::1], int64[::1], int64, int64, int64[::1], int32[::1], "
                    "int32[::1])",
}


def _compile(name: str):
    import numba
    import numba.core.config as numba_config

    from deltaflow.ops.backend import _fused_kernels

    # numba leaves LLVM's SLP vectoriser off by default; these kernels are written for it (their
    # register tile is 64 scalars that it packs into 8 AVX2 registers, 3–5× faster than scalar code).
    # It is read when this compilation builds its passes, so it is switched on for this compilation
    # only and restored, under the lock (no other compilation of the process sees it).
    previous = numba_config.SLP_VECTORIZE
    numba_config.SLP_VECTORIZE = 1
    try:
        return numba.njit(SIGNATURES[name], nogil=True, cache=True, boundscheck=False,
                          fastmath={"contract"})(getattr(_fused_kernels, name))
    finally:
        numba_config.SLP_VECTORIZE = previous


def _executor(workers: int) -> ThreadPoolExecutor:
    global _pool
    if _pool is None or _pool._max_workers < workers:
        _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="deltaflow-conv")
    return _pool


def split_blocks(block_pairs: np.ndarray, parts: int) -> list[tuple[int, int]]:
    """Contiguous block ranges holding about equal numbers of pairs (``block_pairs``: pairs per block)."""
    n = len(block_pairs)
    if parts <= 1 or n <= 1:
        return [(0, n)]
    cum = np.cumsum(block_pairs)
    total = int(cum[-1]) if n else 0
    cuts = [0] + [int(np.searchsorted(cum, total * j / parts)) for j in range(1, parts)] + [n]
    cuts = sorted(set(min(max(c, 0), n) for c in cuts))
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def block_layout(ins: np.ndarray, outs: np.ndarray, offsets: np.ndarray, sizes: np.ndarray, kvol: int,
                 block_rows: int, nblocks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (given offset-major) sorted by (output block, offset): (ins, outs) as int32 and the counts."""
    counts = np.zeros(nblocks * kvol, dtype=np.int64)
    ins_sorted = np.empty(ins.shape[0], dtype=np.int32)
    outs_sorted = np.empty(ins.shape[0], dtype=np.int32)
    _kernel("block_layout")(ins, outs, offsets, sizes, kvol, block_rows, counts, ins_sorted, outs_sorted)
    return ins_sorted, outs_sorted, counts


# Work (multiply-adds) below which a call runs on one thread: a thread hand-off costs ~50 µs.
MIN_FMAS_PER_THREAD = 4_000_000


def run_scatter_conv(x: np.ndarray, w: np.ndarray, ins: np.ndarray, outs: np.ndarray, seg: np.ndarray,
                     block_pairs: np.ndarray, out: np.ndarray) -> None:
    """``out[outs[p]] += x[ins[p]] @ w[k]`` over every block, on torch's current thread count."""
    kern = _kernel("scatter_conv")
    cin, cout = w.shape[1], w.shape[2]
    full = cout - cout % 16
    # (K, C_in, C_out) → (K, tiles, C_in, 16): each tile's weights as contiguous rows
    wt = np.ascontiguousarray(w[:, :, :full].reshape(w.shape[0], cin, full // 16, 16).transpose(0, 2, 1, 3))
    fmas = int(block_pairs.sum()) * cin * cout
    ranges = split_blocks(block_pairs, min(torch.get_num_threads(), max(1, fmas // MIN_FMAS_PER_THREAD)))
    if len(ranges) == 1:
        kern(x, w, wt, ins, outs, seg, ranges[0][0], ranges[0][1], out)
        return
    pool = _executor(len(ranges) - 1)
    futures = [pool.submit(kern, x, w, wt, ins, outs, seg, lo, hi, out) for lo, hi in ranges[1:]]
    kern(x, w, wt, ins, outs, seg, ranges[0][0], ranges[0][1], out)
    for f in futures:
        f.result()


# Pairs summed per register tile pass of the weight gradient: their rows (≤ 256 · (C_in + C_out) floats)
# stay in L2 while every tile of the offset reads them.
WEIGHT_GRAD_PAIR_BLOCK = 256


def run_weight_grad(x: np.ndarray, g: np.ndarray, ins: np.ndarray, outs: np.ndarray, kseg: np.ndarray,
                    gw: np.ndarray) -> None:
    """``gw[k] += Σ_p x[ins[p]]ᵀ g[outs[p]]`` for every offset k, offsets split over torch's thread count
    (each offset whole on one thread)."""
    kern = _kernel("weight_grad")
    cout = g.shape[1]
    full = cout - cout % 16
    gt = np.ascontiguousarray(g[:, :full].reshape(g.shape[0], full // 16, 16).transpose(1, 0, 2))
    per_offset = np.diff(kseg)
    fmas = int(per_offset.sum()) * x.shape[1] * cout
    ranges = split_blocks(per_offset, min(torch.get_num_threads(), max(1, fmas // MIN_FMAS_PER_THREAD)))
    args = (x, gt, g, ins, outs, kseg)
    if len(ranges) == 1:
        kern(*args, ranges[0][0], ranges[0][1], WEIGHT_GRAD_PAIR_BLOCK, gw)
        return
    pool = _executor(len(ranges) - 1)
    futures = [pool.submit(kern, *args, lo, hi, WEIGHT_GRAD_PAIR_BLOCK, gw) for lo, hi in ranges[1:]]
    kern(*args, ranges[0][0], ranges[0][1], WEIGHT_GRAD_PAIR_BLOCK, gw)
    for f in futures:
        f.result()
