"""Neighbour search among grid cells (deltaflow/ops/cell_neighbours.py) with pytorch3d's semantics: hand cases
for radius (strict), k, ties and padding, and the loops of pytorch3d's CPU knn and ball query, transcribed,
on random clouds."""
import itertools
import random

import pytest
import torch

from deltaflow.ops.cell_neighbours import ball_query_cells, knn_cells

GRID = (16, 16)


def cells(*yx):
    return torch.tensor(yx, dtype=torch.int64)


def test_knn_ties_go_to_the_lower_rows_ascending():
    # query (5, 5); rows: 0 (5, 7) d² 4, 1 (5, 6) d² 1, 2 (6, 5) d² 1, 3 (4, 5) d² 1, 4 (5, 5) itself, 5 (3, 5) d² 4
    c = cells([5, 7], [5, 6], [6, 5], [4, 5], [5, 5], [3, 5])
    got = knn_cells(cells([5, 5]), c, 5, GRID)
    # itself, the three at d² 1 by row, then of the two at d² 4 the lower row (0, not 5)
    assert got.tolist() == [[4, 1, 2, 3, 0]]
    assert knn_cells(cells([5, 5]), c, 2, GRID).tolist() == [[4, 1]]


def test_knn_pads_with_row_zero_when_the_cloud_is_small():
    c = cells([1, 1], [9, 9], [1, 3])
    # pytorch3d zero-fills its output: with 3 cells and k = 5 the last two entries are row 0, a real cell
    assert knn_cells(cells([1, 2], [9, 8]), c, 5, GRID).tolist() == [[0, 2, 1, 0, 0], [1, 2, 0, 0, 0]]


def test_knn_reaches_far_cells_beyond_the_first_window():
    c = cells([0, 0], [15, 15], [0, 15], [15, 0], [8, 8])
    # from (0, 1): d² 1, 421, 196, 226, 113 → rows 0, 4, 2, 3, 1
    assert knn_cells(cells([0, 1]), c, 3, GRID).tolist() == [[0, 4, 2]]
    assert knn_cells(cells([0, 1]), c, 5, GRID).tolist() == [[0, 4, 2, 3, 1]]


def test_ball_query_is_strict_first_rows_in_row_order_and_minus_one_padded():
    # query (5, 5), radius 2: d² < 4 only
    c = cells([5, 7], [6, 6], [5, 4], [5, 5], [7, 5], [4, 5])
    # rows within: 1 (d² 2), 2 (d² 1), 3 (0), 5 (1); rows 0 and 4 sit at d² = 4 exactly: out
    assert ball_query_cells(cells([5, 5]), c, 6, 2, GRID).tolist() == [[1, 2, 3, 5, -1, -1]]
    # k = 2: the first two rows inside, not the two nearest (row 3 is the query itself)
    assert ball_query_cells(cells([5, 5]), c, 2, 2, GRID).tolist() == [[1, 2]]
    # a radius just over 2 lets the d² = 4 rows in
    assert ball_query_cells(cells([5, 5]), c, 6, 2.01, GRID).tolist() == [[0, 1, 2, 3, 4, 5]]


def test_the_cuda_kernel_keeps_another_tied_cell():
    # query (0, 0), k = 2; rows (0, 1) d² 1, (1, 0) d² 1, (0, 0) d² 0.
    c = cells([0, 1], [1, 0], [0, 0])
    # CPU: the two smallest (d², row): (0, row 2), (1, row 0)
    assert knn_cells(cells([0, 0]), c, 2, GRID).tolist() == [[2, 0]]
    # CUDA MinK: rows 0, 1 fill slots 0, 1 (the maximum's slot: 0, row 1 being no larger); row 2 replaces
    # slot 0; the output is in slot order
    assert knn_cells(cells([0, 0]), c, 2, GRID, ties="cuda").tolist() == [[2, 1]]
    # a small cloud pads with row 0 there too
    assert knn_cells(cells([0, 0]), c[:1], 3, GRID, ties="cuda").tolist() == [[0, 0, 0]]


def test_inputs_are_checked():
    with pytest.raises(ValueError, match="distinct"):
        knn_cells(cells([1, 1]), cells([1, 1], [1, 1]), 1, GRID)
    with pytest.raises(ValueError, match="inside the 16 × 16 grid"):
        ball_query_cells(cells([1, 1]), cells([16, 1]), 1, 2, GRID)


def _pytorch3d_knn_cpu(q, c, k):
    """pytorch3d's knn_cpu.cpp: a priority queue of (dist, index), then read out largest last; zero-filled."""
    out = []
    for a in q.tolist():
        heap = []
        for j, b in enumerate(c.tolist()):
            d = (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2
            if len(heap) < k or d < max(heap)[0]:
                heap.append((d, j))
                if len(heap) > k:
                    heap.remove(max(heap))
        rows = [j for _, j in sorted(heap)]
        out.append(rows + [0] * (k - len(rows)))
    return torch.tensor(out)


def _pytorch3d_ball_query(q, c, k, radius):
    out = []
    for a in q.tolist():
        rows = []
        for j, b in enumerate(c.tolist()):
            if len(rows) == k:
                break
            if (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 < radius * radius:
                rows.append(j)
        out.append(rows + [-1] * (k - len(rows)))
    return torch.tensor(out)


class _MinK:
    """pytorch3d's mink.cuh ``MinK::add``, transcribed."""

    def __init__(self, k):
        self.k, self.keys, self.vals, self.max_key, self.max_idx = k, [], [], None, 0

    def add(self, key, val):
        if len(self.keys) < self.k:
            self.keys.append(key)
            self.vals.append(val)
            if len(self.keys) == 1 or key > self.max_key:
                self.max_key, self.max_idx = key, len(self.keys) - 1
        elif key < self.max_key:
            self.keys[self.max_idx], self.vals[self.max_idx] = key, val
            self.max_key = key
            for i, cur in enumerate(self.keys):
                if cur > self.max_key:
                    self.max_key, self.max_idx = cur, i


def _pytorch3d_knn_cuda(q, c, k):
    out = []
    for a in q.tolist():
        mink = _MinK(k)
        for j, b in enumerate(c.tolist()):
            mink.add((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2, j)
        out.append(mink.vals + [0] * (k - len(mink.vals)))
    return torch.tensor(out)


@pytest.mark.parametrize("seed", range(4))
def test_equals_pytorch3d_loops_on_random_clouds(seed):
    rng = random.Random(seed)
    H, W = (24, 40) if seed % 2 else (64, 64)
    every = list(itertools.product(range(H), range(W)))
    for P in (1, 6, 120, 600):
        c = torch.tensor(rng.sample(every, P))
        q = torch.tensor(rng.sample(every, 30))
        for k in (1, 8, 30):
            assert torch.equal(knn_cells(q, c, k, (H, W)), _pytorch3d_knn_cpu(q, c, k)), (P, k)
            assert torch.equal(knn_cells(q, c, k, (H, W), ties="cuda"), _pytorch3d_knn_cuda(q, c, k)), (P, k)
        for k, radius in ((8, 3), (128, 11), (5, 2.5)):
            assert torch.equal(ball_query_cells(q, c, k, radius, (H, W)), _pytorch3d_ball_query(q, c, k, radius))
