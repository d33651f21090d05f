"""Which points of a sweep lie near a box: a grid of the points' xy cells, built once per sweep, so each
box looks only at the points of the few cells it covers (the box tests of the label rules)."""
from __future__ import annotations

import numpy as np

CELL_M = 4.0            # cell side; a wide sweep gets larger cells (at most 255 × 255 of them)
MAX_CELLS_PER_AXIS = 255


class PointGrid:
    """``near(centre, reach)``: the sorted indices of the points with centre − reach ≤ x ≤ centre + reach
    and |y − centre_y|, |z − centre_z| ≤ reach (the same comparisons, hence the same points, as a search
    of the points sorted by x)."""

    def __init__(self, points: np.ndarray, cell_m: float = CELL_M):
        self.points = points
        # Per column: numpy reduces an (N, 2) array along its long axis far slower than two 1-D arrays.
        x, y = (np.asarray(points[:, k], dtype=np.float64) for k in (0, 1))
        self.lo = np.array([x.min(), y.min()]) if len(x) else np.zeros(2)
        span = max(x.max() - self.lo[0], y.max() - self.lo[1]) if len(x) else 0.0
        self.cell = max(cell_m, float(span) / MAX_CELLS_PER_AXIS * (1 + 1e-9))
        i = np.minimum(((x - self.lo[0]) / self.cell).astype(np.int64), MAX_CELLS_PER_AXIS - 1)
        j = np.minimum(((y - self.lo[1]) / self.cell).astype(np.int64), MAX_CELLS_PER_AXIS - 1)
        self.nx = int(i.max()) + 1 if len(x) else 1
        self.ny = int(j.max()) + 1 if len(x) else 1
        key = (i * self.ny + j).astype(np.uint16)     # 16-bit keys: a radix sort
        self.order = np.argsort(key, kind="stable")
        self.starts = np.concatenate(([0], np.cumsum(np.bincount(key, minlength=self.nx * self.ny))))

    def _cells(self, lo: float, hi: float, axis: int, n: int) -> tuple[int, int]:
        """The cell range holding every point of [lo, hi] along ``axis`` (one cell of slack each side)."""
        a = int(np.floor((lo - self.lo[axis]) / self.cell)) - 1
        b = int(np.floor((hi - self.lo[axis]) / self.cell)) + 1
        return max(a, 0), min(b, n - 1)

    def near(self, centre: np.ndarray, reach: float) -> np.ndarray:
        x_lo, x_hi = centre[0] - reach, centre[0] + reach
        i0, i1 = self._cells(x_lo, x_hi, 0, self.nx)
        j0, j1 = self._cells(centre[1] - reach, centre[1] + reach, 1, self.ny)
        if i0 > i1 or j0 > j1:
            return np.zeros(0, dtype=np.int64)
        idx = np.concatenate([self.order[self.starts[i * self.ny + j0]:self.starts[i * self.ny + j1 + 1]]
                              for i in range(i0, i1 + 1)])
        p = self.points[idx]
        close = (p[:, 0] >= x_lo) & (p[:, 0] <= x_hi) & (np.abs(p[:, 1:] - centre[1:]) <= reach).all(axis=1)
        return np.sort(idx[close])
