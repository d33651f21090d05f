"""Which CPU kernel runs the sparse convolutions, and running it on the threads the thread policy allows.

- ``numba``: the fused gather–GEMM–scatter of ``_fused_kernels.py`` compiled by numba (a wheel: no
  compiler at install or at run). Compiled on first use (about 10 s) and cached on disk beside its
  source (or in numba's user cache), so later processes load it in about a second.
- ``torch``: the pure-PyTorch path of ``torch_backend.py`` (gather, per-offset GEMM, scatter). Used
  when numba is not importable, for other dtypes than float32, off the CPU, and where
  ``DELTAFLOW_CPU_KERNEL=torch`` (or :func:`set_cpu_kernel`) asks for it.

A kernel call is split into contiguous ranges of output blocks (or offsets), as many as torch's current
thread count — which is what the thread policy set for this step. The ranges run on torch's own OpenMP
team: each kernel has a task function compiled as a C callback, handed to the ``GOMP_parallel`` of the
OpenMP runtime torch loaded (libgomp's stable entry point, also exported by LLVM's and Intel's
runtimes). Its threads are the ones torch's ops just used, still spinning for work, so they start at once
and no second pool competes with them: with Python threads instead (the fallback where no such runtime is
found), a 16-channel conv right after a torch op ran no faster on 2 threads than on 1 (5.0 ms both; torch's
idle threads spin for a while and took the second core), and numba's own OpenMP layer brings a second
libgomp whose pool spins beside torch's. Each block is computed whole by one thread, so results are the
same bits at any thread count.
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

CPU_KERNELS = ("numba", "torch")
_forced: str | None = None
_lock = threading.RLock()   # compiling the tasks compiles the kernels they call
_compiled: dict[str, object] = {}
_failure: str | None = None
_pool: ThreadPoolExecutor | None = None
_omp: dict | None = None          # {"tasks": {name: address}, "parallel": GOMP_parallel, "library": path}
_omp_failure: str | None = None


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

    return (f"numba {numba.__version__} (fused gather–GEMM–scatter, register-tiled 4×16; up to 128 output "
            f"channels, wider convs on the torch path) on {parallel_runtime()}")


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
    "weight_grad": "void(float32[:, ::1], float32[:, ::1], int32[::1], int32[::1], int64[::1], int64, int64, int64, "
                   "float32[:, :, ::1])",
    "weight_grad_direct": "void(float32[:, ::1], float32[:, :, ::1], float32[:, ::1], int32[::1], int32[::1], "
                          "int64[::1], int64, int64, int64, float32[:, :, ::1])",
    "block_layout": "void(int32[::1], int32[::1], int64[::1], int64, int64[::1], int32[::1], int32[::1])",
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
        kernel = numba.njit(SIGNATURES[name], nogil=True, cache=True, boundscheck=False,
                            fastmath={"contract"})(getattr(_fused_kernels, name))
    finally:
        numba_config.SLP_VECTORIZE = previous
    setattr(_fused_kernels, f"{name}_jit", kernel)   # what its task function calls
    return kernel


def _executor(workers: int) -> ThreadPoolExecutor:
    global _pool
    if _pool is None or _pool._max_workers < workers:
        _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="deltaflow-conv")
    return _pool


def _openmp_library() -> str | None:
    """The OpenMP runtime this process has loaded (torch's), from /proc/self/maps; None elsewhere."""
    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return None
    found = []
    for line in maps:
        path = line.split()[-1] if line.split() else ""
        name = os.path.basename(path)
        if path.startswith("/") and name.startswith(("libgomp", "libiomp5", "libomp")) and ".so" in name:
            found.append(path)
    if not found:
        return None
    torch_dir = str(Path(torch.__file__).resolve().parent)
    return next((p for p in found if p.startswith(torch_dir)), found[0])


def _openmp_tasks() -> dict | None:
    """The kernels' task functions as C callbacks and the runtime's GOMP_parallel, or None (then
    ``_omp_failure`` says why, and calls fall back to Python threads)."""
    global _omp, _omp_failure
    if _omp is not None or _omp_failure is not None:
        return _omp
    with _lock:
        if _omp is not None or _omp_failure is not None:
            return _omp
        try:
            _omp = _compile_tasks()
        except Exception as exc:
            _omp_failure = f"{type(exc).__name__}: {exc}"
        return _omp


def _compile_tasks() -> dict:
    import llvmlite.binding as llvm
    import numba
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    from deltaflow.ops.backend import _fused_kernels
    from deltaflow.ops.backend.fused_kernels_source import TASK_ARGS

    library = _openmp_library()
    if library is None:
        raise RuntimeError("no OpenMP runtime loaded in this process")
    runtime = ctypes.CDLL(library)
    parallel = runtime.GOMP_parallel
    parallel.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
    parallel.restype = None
    llvm.load_library_permanently(library)   # the compiled tasks call its omp_get_thread_num by name

    @intrinsic
    def as_pointer(typingctx, address):
        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], cgutils.voidptr_t)
        return types.voidptr(address), codegen

    _fused_kernels.carray = numba.carray
    _fused_kernels.as_pointer = as_pointer
    _fused_kernels.omp_thread_num = types.ExternalFunction("omp_get_thread_num", types.int32())
    _fused_kernels.omp_num_threads = types.ExternalFunction("omp_get_num_threads", types.int32())
    tasks = {}
    for name in TASK_ARGS:
        if _kernel(name) is None:
            raise RuntimeError(f"kernel {name} unavailable: {_failure}")
        task = numba.cfunc(types.void(types.voidptr), cache=True)(getattr(_fused_kernels, f"{name}_task"))
        tasks[name] = task.address
    return {"tasks": tasks, "parallel": parallel, "library": library}


def split_blocks(block_pairs: np.ndarray, parts: int) -> list[tuple[int, int]]:
    """Contiguous block ranges holding about equal numbers of pairs (``block_pairs``: pairs per block)."""
    n = len(block_pairs)
    if parts <= 1 or n <= 1:
        return [(0, n)]
    cum = np.cumsum(block_pairs)
    total = int(cum[-1])
    cuts = [0] + [int(np.searchsorted(cum, total * j / parts)) for j in range(1, parts)] + [n]
    cuts = sorted(set(min(max(c, 0), n) for c in cuts))
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def pack(ranges: list[tuple[int, int]], args: list) -> np.ndarray:
    """A task's int64 argument array: range count, the ranges, then each argument (an array: its address
    and shape; an integer: itself), in the order of ``TASK_ARGS`` without lo / hi."""
    out = [len(ranges)]
    for lo, hi in ranges:
        out += [lo, hi]
    for a in args:
        if isinstance(a, np.ndarray):
            if not a.flags.c_contiguous:
                raise ValueError("task arrays must be C-contiguous")
            out += [a.ctypes.data, *a.shape]
        else:
            out.append(int(a))
    return np.array(out, dtype=np.int64)


def run_ranges(name: str, before: tuple, after: tuple, ranges: list[tuple[int, int]]) -> None:
    """``kernel(*before, lo, hi, *after)`` for every range, one range per thread: on torch's OpenMP team
    where it can be reached, else on Python threads (the kernels release the GIL)."""
    kern = _kernel(name)
    if len(ranges) == 1:
        kern(*before, ranges[0][0], ranges[0][1], *after)
        return
    omp = _openmp_tasks()
    if omp is not None:
        packed = pack(ranges, list(before) + list(after))
        omp["parallel"](omp["tasks"][name], packed.ctypes.data, len(ranges), 0)
        return
    pool = _executor(len(ranges) - 1)
    futures = [pool.submit(kern, *before, lo, hi, *after) for lo, hi in ranges[1:]]
    kern(*before, ranges[0][0], ranges[0][1], *after)
    for f in futures:
        f.result()


def parallel_runtime() -> str:
    """How kernel calls are spread over threads, for ``deltaflow info``."""
    omp = _openmp_tasks()
    if omp is not None:
        return f"torch's OpenMP team ({os.path.basename(omp['library'])})"
    return f"Python threads (no OpenMP runtime to share: {_omp_failure})"


def block_layout(ins: np.ndarray, outs: np.ndarray, kseg: np.ndarray, block_rows: int,
                 nblocks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs given offset by offset (``kseg``) sorted by (output block, offset): (ins, outs) and the
    pair count of every (block, offset)."""
    counts = np.zeros(nblocks * (kseg.shape[0] - 1), dtype=np.int64)
    ins_sorted = np.empty(ins.shape[0], dtype=np.int32)
    outs_sorted = np.empty(ins.shape[0], dtype=np.int32)
    _kernel("block_layout")(ins, outs, kseg, block_rows, counts, ins_sorted, outs_sorted)
    return ins_sorted, outs_sorted, counts


def tiles_of_16(a: np.ndarray) -> np.ndarray:
    """(…, R, C) → (…, C // 16, R, 16), contiguous: the first C − C mod 16 columns as 16-wide tiles, each
    tile's rows side by side (the layout the kernels' register tiles read)."""
    full = a.shape[-1] - a.shape[-1] % 16
    tiled = a[..., :full].reshape(*a.shape[:-1], full // 16, 16)
    return np.ascontiguousarray(np.moveaxis(tiled, -2, -3))


# Work (multiply-adds) below which a call runs on one thread: a thread hand-off costs ~50 µs.
MIN_FMAS_PER_THREAD = 4_000_000


def run_scatter_conv(x: np.ndarray, w: np.ndarray, ins: np.ndarray, outs: np.ndarray, seg: np.ndarray,
                     block_pairs: np.ndarray, out: np.ndarray) -> None:
    """``out[outs[p]] += x[ins[p]] @ w[k]`` over every block, on torch's current thread count."""
    cin, cout = w.shape[1], w.shape[2]
    wt = tiles_of_16(w)   # (K, tiles, C_in, 16): each tile's weights as contiguous rows
    fmas = int(block_pairs.sum()) * cin * cout
    ranges = split_blocks(block_pairs, min(torch.get_num_threads(), max(1, fmas // MIN_FMAS_PER_THREAD)))
    run_ranges("scatter_conv", (x, w, wt, ins, outs, seg), (out,), ranges)


# Pairs summed per register tile pass of the weight gradient: their rows (≤ 256 · (C_in + C_out) floats)
# stay in L2 while every tile of the offset reads them.
WEIGHT_GRAD_PAIR_BLOCK = 256
# Up to this C_in · C_out the weight gradient reads the pairs' rows where they are (``weight_grad_direct``);
# above it, it copies each block's rows into tile-major buffers first (``weight_grad``). Measured on the
# level-1 map of the real AV2 frame (1 thread, GFLOP/s direct → buffered): 16² 17.5 → 10.0, 32² 13.4 →
# 13.2, 64² 17.0 → 20.6.
DIRECT_WEIGHT_GRAD_MAX = 32 * 32
# Above this C_in · C_out the weight gradient is the torch path's GEMM per offset over gathered rows
# (MKL runs a long-inner-dimension GEMM near its roof; the kernel reached 20 GFLOP/s a thread at 64²).
FUSED_WEIGHT_GRAD_MAX = 64 * 64


def run_weight_grad(x: np.ndarray, g: np.ndarray, ins: np.ndarray, outs: np.ndarray, kseg: np.ndarray,
                    gw: np.ndarray) -> None:
    """``gw[k] += Σ_p x[ins[p]]ᵀ g[outs[p]]`` for every offset k, offsets split over torch's thread count
    (each offset whole on one thread)."""
    cin, cout = x.shape[1], g.shape[1]
    if cin * cout <= DIRECT_WEIGHT_GRAD_MAX:
        name, args = "weight_grad_direct", (x, tiles_of_16(g), g, ins, outs, kseg)
    else:
        name, args = "weight_grad", (x, g, ins, outs, kseg)
    per_offset = np.diff(kseg)
    fmas = int(per_offset.sum()) * cin * cout
    ranges = split_blocks(per_offset, min(torch.get_num_threads(), max(1, fmas // MIN_FMAS_PER_THREAD)))
    run_ranges(name, args, (WEIGHT_GRAD_PAIR_BLOCK, gw), ranges)
