"""The box-query grid gives the same points as testing every point, and the blocked plane scores the
same counts as the whole distance matrix (both only make the label and ground steps faster)."""
import numpy as np

from deltaflow.data.ground.fit import SCORE_CHUNK, inlier_counts
from deltaflow.data.point_index import PointGrid


def _brute(points, centre, reach):
    p = points
    ok = (p[:, 0] >= centre[0] - reach) & (p[:, 0] <= centre[0] + reach) & (np.abs(p[:, 1:] - centre[1:]) <= reach).all(1)
    return np.flatnonzero(ok)


def test_grid_near_equals_testing_every_point():
    rng = np.random.default_rng(0)
    for n, scale in ((1, 1.0), (500, 3.0), (40000, 80.0), (20000, 2000.0)):   # the last: cells grow past 4 m
        points = (rng.normal(size=(n, 3)) * scale).astype(np.float32)
        points[: n // 4, 0] = np.round(points[: n // 4, 0])                  # ties on the cell edges
        grid = PointGrid(points)
        assert grid.nx <= 255 and grid.ny <= 255
        for _ in range(40):
            centre = points[rng.integers(n)].astype(np.float64) + rng.normal(size=3)
            reach = float(rng.uniform(0.0, 12.0))
            got = grid.near(centre, reach)
            np.testing.assert_array_equal(got, _brute(points, centre, reach))
        far = grid.near(np.array([1e6, 1e6, 0.0]), 1.0)
        assert far.dtype == np.int64 and len(far) == 0


def test_blocked_inlier_counts_equal_the_whole_matrix():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(3 * SCORE_CHUNK + 17, 3)) * [20.0, 20.0, 0.3]
    normals = rng.normal(size=(90, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = rng.normal(size=90) * 0.2
    whole = (np.abs(points @ normals.T + offsets) <= 0.3).sum(axis=0)
    np.testing.assert_array_equal(inlier_counts(points, normals, offsets, 0.3), whole)
    assert whole.max() > 100 and whole.min() < whole.max()
