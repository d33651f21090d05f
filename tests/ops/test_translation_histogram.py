"""ICP-Flow's translation histogram: the reference grid, counts by hand, numba = numpy, and its peaks."""
import numpy as np
import pytest

from deltaflow.ops import translation_histogram as th
from deltaflow.ops.backend.cpu_kernels import using_cpu_kernel


def test_the_reference_grid_of_the_published_settings():
    g = th.TranslationGrid(1.67, 0.1)
    assert g.shape == (35, 35, 3)
    assert g.lo.tolist() == pytest.approx([-1.67, -1.67, -0.1])
    assert g.hi.tolist() == pytest.approx([1.73, 1.73, 0.1])
    # a peak's translation is the axis value at its index (−1.67 + 0.1 k), not the bin's centre
    assert g.translation((22, 14, 1)) == pytest.approx([0.53, -0.27, 0.0], abs=1e-6)


def test_counts_by_hand():
    g = th.TranslationGrid(1.67, 0.1)
    src = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    dst = np.array([[0.5, -0.3, 0.02],   # − src0 = (0.5, −0.3, 0.02): bin (22, 14, 1); − src1 = (−0.5, −1.3, 0.02): (12, 3, 1)
                    [5.0, 0.0, 0.0],     # out of range for both
                    [0.0, 0.0, 0.1]])    # dz = 0.1: the grid is [−0.1, 0.1), left out
    # floor((0.5 + 1.67) / 3.4 · 35) = 22, floor((−0.3 + 1.67) / 3.4 · 35) = 14, floor(0.12 / 0.2 · 3) = 1
    # floor((−0.5 + 1.67) / 3.4 · 35) = 12, floor((−1.3 + 1.67) / 3.4 · 35) = 3
    h = th.translation_histogram(src, dst, g)
    assert h.sum() == 2 and h[22, 14, 1] == 1 and h[12, 3, 1] == 1


def test_numba_kernel_equals_the_numpy_count():
    rng = np.random.default_rng(3)
    src = rng.uniform(-2, 2, (700, 3)).astype(np.float32)
    src[:, 2] *= 0.05
    dst = src[rng.permutation(700)[:500]] + [0.4, 0.2, 0.0]
    g = th.TranslationGrid(1.67, 0.1)
    fast = th.translation_histogram(src, dst, g)
    assert th._count_kernel() is not None              # numba is a dependency: the kernel ran
    with using_cpu_kernel("torch"):
        slow = th.translation_histogram(src, dst, g)
    assert fast.sum() > 1000 and np.array_equal(fast, slow)


def test_peaks_are_local_maxima_largest_first():
    h = np.zeros((35, 35, 3), np.int64)
    h[22, 14, 1] = 50
    h[20, 14, 1] = 30      # within the 11-bin window of the 50: suppressed
    h[2, 30, 0] = 40       # a peak of its own
    h[5, 5, 2] = 7
    peaks = th.histogram_peaks(h, k=5, kernel_size=11)
    assert peaks[:3] == [(22, 14, 1), (2, 30, 0), (5, 5, 2)]
    assert len(peaks) == 5 and all(h[p] == 0 for p in peaks[3:])   # filled with empty bins, as the reference
