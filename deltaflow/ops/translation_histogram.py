"""ICP-Flow's initial guess: a histogram of every pairwise translation between two segments, and its peaks.

The reference (OpenSceneFlow ``assets/cuda/histlib``, a CUDA extension, and ``estimate_init_pose_batch``
in ``src/models/basic/icpflow_lib.py``) counts, for every pair (i of dst, j of src), the translation
v = dst_i − src_j into a grid over [min, max) per axis,

    bin = floor((v − min) / (max − min) · len)      (float32 arithmetic, as the kernel's),

where the axis values are ``torch.arange(−r, r + step − 1e-8, step)`` (x, y: r = ``translation_frame``;
z: r = ``step``), ``min``/``max`` their first and last values and ``len`` their count. So with the published
1.67 m and 0.1 m, x and y have 35 values −1.67 … 1.73 and the grid spans [−1.67, 1.73) in bins of
3.4/35 ≈ 0.0971 m; z has 3 values over [−0.1, 0.1). A peak's translation is the axis *value* at its bin
index (−1.67 + 0.1·k, the reference's ``bins_x[idx] + thres_dist // 2``, where ``0.1 // 2`` is 0), not the
bin's centre: the guess is refined by ICP anyway, and keeping the reference's values keeps its matches.

Peaks: non-maximum suppression by an 11³ max-pool (a bin is a peak where it equals the window's maximum),
then the ``k`` = 5 largest (``torch.topk``, as the reference).

The counting is a numba kernel (src sorted by x, so each dst point visits only the src points whose x
difference can fall in the grid); without numba, the same count by numpy over chunks of pairs.
"""
from __future__ import annotations

import math

import numpy as np
import torch

_kernel_cache: dict[str, object] = {}


def axis_values(half_range: float, step: float) -> np.ndarray:
    """The reference's ``torch.arange(−r, r + step − 1e-8, step)`` (float32)."""
    return torch.arange(-half_range, half_range + step - 1e-8, step).numpy()


class TranslationGrid:
    """The histogram grid of ICP-Flow for ``translation_frame`` (x, y) and ``step`` (= ``thres_dist``)."""

    def __init__(self, translation_frame: float, step: float):
        self.values = [axis_values(translation_frame, step), axis_values(translation_frame, step),
                       axis_values(step, step)]
        self.lo = np.array([v[0] for v in self.values], np.float32)
        self.hi = np.array([v[-1] for v in self.values], np.float32)
        self.shape = tuple(len(v) for v in self.values)

    def translation(self, index: tuple[int, int, int]) -> np.ndarray:
        return np.array([self.values[a][index[a]] for a in range(3)], np.float64)


def _count_py(dst, src_sorted, lo, hi, lens, out):
    """out[bx, by, bz] += 1 for every pair with dst_i − src_j in [lo, hi) on every axis (float32)."""
    span = hi - lo
    n_src = src_sorted.shape[0]
    for i in range(dst.shape[0]):
        # dst_x − src_x ∈ [lo_x, hi_x)  ⇔  src_x ∈ (dst_x − hi_x, dst_x − lo_x]; the search bounds get 1 mm
        # of slack against float32 rounding, and the exact test below decides
        first = np.searchsorted(src_sorted[:, 0], dst[i, 0] - hi[0] - np.float32(1e-3))
        last = np.searchsorted(src_sorted[:, 0], dst[i, 0] - lo[0] + np.float32(1e-3), side="right")
        for j in range(first, min(last, n_src)):
            vx = dst[i, 0] - src_sorted[j, 0]
            vy = dst[i, 1] - src_sorted[j, 1]
            vz = dst[i, 2] - src_sorted[j, 2]
            if lo[0] <= vx < hi[0] and lo[1] <= vy < hi[1] and lo[2] <= vz < hi[2]:
                px = int(math.floor((vx - lo[0]) / span[0] * lens[0]))
                py = int(math.floor((vy - lo[1]) / span[1] * lens[1]))
                pz = int(math.floor((vz - lo[2]) / span[2] * lens[2]))
                out[px, py, pz] += 1


def _count_kernel():
    """The compiled count, or None where numba is missing, fails, or the torch kernel is asked for."""
    from deltaflow.ops.backend.cpu_kernels import numba_available, requested_cpu_kernel

    if requested_cpu_kernel() != "numba" or not numba_available():
        return None
    if "numba" not in _kernel_cache:
        fn = None
        try:
            import numba

            fn = numba.njit("void(float32[:, ::1], float32[:, ::1], float32[::1], float32[::1], "
                            "float32[::1], int64[:, :, ::1])", cache=True, nogil=True)(_count_py)
        except Exception:   # a numba that cannot build it: the numpy count below is the same function
            fn = None
        _kernel_cache["numba"] = fn
    return _kernel_cache["numba"]


def _count_numpy(dst, src, lo, hi, lens, out, chunk: int = 1 << 22) -> None:
    span = hi - lo
    rows = max(1, chunk // max(1, len(src)))
    for s in range(0, len(dst), rows):
        v = dst[s:s + rows, None, :] - src[None, :, :]             # float32, as the kernel
        v = v.reshape(-1, 3)
        v = v[((v >= lo) & (v < hi)).all(axis=1)]
        p = np.floor((v - lo) / span * lens).astype(np.int64)
        np.add.at(out, (p[:, 0], p[:, 1], p[:, 2]), 1)


def translation_histogram(src: np.ndarray, dst: np.ndarray, grid: TranslationGrid) -> np.ndarray:
    """Counts (len_x, len_y, len_z) int64 of the translations dst_i − src_j over every pair of points."""
    src = np.ascontiguousarray(src, np.float32)
    dst = np.ascontiguousarray(dst, np.float32)
    out = np.zeros(grid.shape, np.int64)
    if len(src) == 0 or len(dst) == 0:
        return out
    lens = np.array(grid.shape, np.float32)
    kernel = _count_kernel()
    if kernel is not None:
        order = np.argsort(src[:, 0], kind="stable")
        kernel(dst, np.ascontiguousarray(src[order]), grid.lo, grid.hi, lens, out)
    else:
        _count_numpy(dst, src, grid.lo, grid.hi, lens, out)
    return out


def histogram_peaks(hist: np.ndarray, k: int = 5, kernel_size: int = 11) -> list[tuple[int, int, int]]:
    """Bin indices of the ``k`` largest local maxima (``kernel_size``³ max-pool NMS), largest first, as the
    reference: a bin survives where it equals its window's maximum, then ``torch.topk`` of the survivors
    (bins that did not survive count 0, so fewer than ``k`` peaks are filled with empty bins)."""
    x = torch.from_numpy(hist.astype(np.float32))[None, None]
    pooled = torch.nn.functional.max_pool3d(x, kernel_size=kernel_size, stride=1, padding=(kernel_size - 1) // 2)
    kept = x * (x == pooled).float()
    _, idx = torch.topk(kept.view(-1), k=min(k, kept.numel()))
    h, w, d = hist.shape
    return [(int(i) // d // w % h, int(i) // d % w, int(i) % d) for i in idx]
