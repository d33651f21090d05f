"""A pose image with one pose per column (the TOP LiDAR's firing times) is converted once per column:
the points are the per-pixel conversion's, bit for bit; rigid moves by columns equal the 4×4 products."""
import numpy as np

from deltaflow.data.waymo.range_image import apply_rigid, euler_pose_matrices, pixel_points


def test_column_poses_give_the_per_pixel_points_bit_for_bit():
    rng = np.random.default_rng(0)
    h, w = 8, 300
    rows, cols = np.nonzero(rng.random((h, w)) < 0.7)
    ranges = rng.uniform(1.0, 70.0, len(rows)).astype(np.float32)
    incl = np.sort(rng.uniform(-0.3, 0.05, h))
    extrinsic = euler_pose_matrices(np.array([0.01, -0.02, 0.3, 1.4, 0.1, 2.1]))
    column_pose = np.zeros((w, 6), dtype=np.float32)
    column_pose[:, :3] = rng.normal(size=(w, 3)) * [0.01, 0.01, 1.0]
    column_pose[:, 3:] = rng.normal(size=(w, 3)) * [300.0, 300.0, 5.0] + [1e3, -2e3, 0.0]
    frame_pose = euler_pose_matrices(column_pose[w // 2].astype(np.float64))
    per_pixel = pixel_points(rows, cols, ranges, incl, w, extrinsic, column_pose[cols], frame_pose)
    per_column = pixel_points(rows, cols, ranges, incl, w, extrinsic, frame_pose=frame_pose, column_pose=column_pose)
    assert per_column.tobytes() == per_pixel.tobytes()
    assert np.abs(per_pixel).max() < 1e4 and len(per_pixel) > 1000


def test_apply_rigid_is_the_4x4_product():
    rng = np.random.default_rng(1)
    T = euler_pose_matrices(np.array([0.1, -0.2, 2.0, 10.0, -5.0, 1.0]))
    p = rng.normal(size=(500, 3)) * 30
    np.testing.assert_allclose(apply_rigid(T, p), p @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(apply_rigid(T, apply_rigid(T, p), inverse=True), p, atol=1e-12)
