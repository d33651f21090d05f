import numpy as np
import torch

from deltaflow.ops.voxelize import coords_from_keys, linear_keys, lookup_keys, voxelize

VOXEL = (0.2, 0.2, 0.2)
RANGE = (-1.0, -1.0, -0.4, 1.0, 1.0, 0.4)
GRID = (10, 10, 4)


def test_floor_and_range_rules():
    pts = torch.tensor([
        [-1.0, -1.0, -0.4],     # exactly the minimum → voxel 0
        [0.99, 0.0, 0.0],       # last cell on x
        [1.0, 0.0, 0.0],        # exactly the maximum → outside (c == grid)
        [-1.01, 0.0, 0.0],      # below the minimum → outside
        [0.05, -0.05, 0.39],    # floor of negative offsets: y cell 4
        [float("nan"), 0.0, 0.0],
        [float("inf"), 0.0, 0.0],
    ])
    vox = voxelize(pts, torch.zeros(7, dtype=torch.long), VOXEL, RANGE, GRID)
    assert vox.kept.tolist() == [True, True, False, False, True, False, False]
    # kept points are listed voxel by voxel: row 4's voxel (5, 4, 3) sorts before row 1's (9, 5, 2)
    assert vox.kept_rows.tolist() == [0, 4, 1]
    assert vox.point_coords.tolist() == [[0, 0, 0, 0], [0, 5, 4, 3], [0, 9, 5, 2]]


def test_voxels_are_sorted_by_batch_then_xyz_and_counted():
    pts = torch.tensor([[0.5, 0.5, 0.0], [-0.5, 0.5, 0.0], [0.51, 0.52, 0.01], [-0.5, 0.5, 0.0]])
    b = torch.tensor([1, 1, 1, 0])
    vox = voxelize(pts, b, VOXEL, RANGE, GRID)
    assert vox.voxel_coords.tolist() == [[0, 2, 7, 2], [1, 2, 7, 2], [1, 7, 7, 2]]
    assert vox.num_points.tolist() == [1, 1, 2]
    assert vox.kept_rows.tolist() == [3, 1, 0, 2]   # voxel by voxel, ascending rows within a voxel
    assert vox.point_to_voxel.tolist() == [0, 1, 2, 2]
    assert vox.segments.sum(pts[vox.kept_rows]).tolist() == [pts[3].tolist(), pts[1].tolist(), (pts[0] + pts[2]).tolist()]


def test_keys_round_trip_and_lookup():
    coords = torch.tensor([[0, 1, 2, 3], [2, 9, 9, 3], [1, 0, 0, 0]])
    keys = linear_keys(coords, GRID)
    assert keys.tolist() == [((0 * 10 + 1) * 10 + 2) * 4 + 3, ((2 * 10 + 9) * 10 + 9) * 4 + 3, 400]
    assert torch.equal(coords_from_keys(keys, GRID), coords)
    sk, order = torch.sort(keys)
    pos, found = lookup_keys(sk, torch.tensor([400, 5, keys[1].item()]))
    assert found.tolist() == [True, False, True]
    assert order[pos[found]].tolist() == [2, 1]


def test_matches_numpy_floor_on_random_points():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1.2, 1.2, size=(5000, 3)).astype(np.float32)
    vox = voxelize(torch.from_numpy(p), torch.zeros(5000, dtype=torch.long), VOXEL, RANGE, GRID)
    c = np.floor((p - np.float32([-1.0, -1.0, -0.4])) / np.float32(0.2)).astype(int)
    inside = ((c >= 0) & (c < np.array(GRID))).all(1)
    assert np.array_equal(vox.kept.numpy(), inside)
    assert np.array_equal(np.sort(vox.kept_rows.numpy()), np.flatnonzero(inside))
    assert np.array_equal(vox.point_coords[:, 1:].numpy(), c[vox.kept_rows.numpy()])
    keys = vox.voxel_keys[vox.point_to_voxel]
    assert bool((keys[1:] >= keys[:-1]).all())  # voxel by voxel


def test_int32_and_int64_keys_agree_for_batches():
    """Batches whose keys exceed int32 take the int64 path; both give the same voxels and order."""
    from deltaflow.ops.voxelize import _kept_point_keys

    rng = np.random.default_rng(1)
    c = torch.from_numpy(rng.integers(0, 4, size=(200, 3)).astype(np.float32))
    b = torch.from_numpy(rng.integers(0, 3, size=200))
    k32 = _kept_point_keys(c, b, (4, 4, 4))
    assert k32.dtype == torch.int32
    assert torch.equal(k32.long(), linear_keys(torch.cat([b[:, None], c.long()], 1), (4, 4, 4)))
    big = (2048, 2048, 1024)  # 2³² cells: int64 keys
    k64 = _kept_point_keys(c, b, big)
    assert k64.dtype == torch.int64
    assert torch.equal(k64, linear_keys(torch.cat([b[:, None], c.long()], 1), big))


def test_single_sample_needs_no_batch_index():
    rng = np.random.default_rng(2)
    p = torch.from_numpy(rng.uniform(-1.2, 1.2, size=(500, 3)).astype(np.float32))
    a = voxelize(p, torch.zeros(500, dtype=torch.long), VOXEL, RANGE, GRID)
    b = voxelize(p, None, VOXEL, RANGE, GRID)
    for field in ("kept", "kept_rows", "point_to_voxel", "voxel_keys", "voxel_cells", "voxel_batch", "voxel_coords"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
