"""Rigid registration of two point sets: the least-squares rigid fit (Kabsch/Umeyama without scale) and
point-to-point ICP with a correspondence distance, as ICP-Flow runs them (pytorch3d's
``iterative_closest_point`` and ``corresponding_points_alignment`` as the reference modifies them).

Everything is float64 numpy on the CPU with scipy's KD-tree for nearest neighbours: the segments ICP-Flow
registers hold at most ``max_points`` (10,000) points each, where a tree query is a few milliseconds and
a batched GPU search would buy nothing on a CPU.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def rigid_fit(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The 4×4 rigid transform T minimising Σ w‖T·src − dst‖² (no reflection, no scale).

    With no weight at all the identity is returned (the reference's degenerate case: zero cross-covariance
    gives R = I and both centroids 0)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    total = w.sum()
    T = np.eye(4)
    if total <= 0:
        return T
    mu_s = (w[:, None] * src).sum(0) / total
    mu_d = (w[:, None] * dst).sum(0) / total
    cov = ((src - mu_s) * w[:, None]).T @ (dst - mu_d) / total
    U, _, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    E[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0   # the nearest rotation, never a reflection
    R = (U @ E @ Vt).T                                   # maps src onto dst: dst ≈ R src + t
    T[:3, :3] = R
    T[:3, 3] = mu_d - R @ mu_s
    return T


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def mean_nearest_distance(src: np.ndarray, dst_tree: cKDTree) -> float:
    """Mean distance from every ``src`` point to its nearest point of the tree's cloud."""
    return float(dst_tree.query(src, k=1)[0].mean())


def icp(src: np.ndarray, dst: np.ndarray, init: np.ndarray, max_distance: float, iterations: int = 100,
        relative_rmse: float = 1e-6, dst_tree: cKDTree | None = None) -> tuple[np.ndarray, int]:
    """Point-to-point ICP of ``src`` onto ``dst`` from ``init`` (4×4): (the transform, iterations run).

    Each iteration pairs every point of the current ``src`` with its nearest ``dst`` point, keeps the pairs
    within ``max_distance``, and refits the transform of the *initial* cloud to them (so errors do not
    accumulate); it stops when the RMSE of the kept pairs drops by a relative ``relative_rmse`` or less."""
    tree = dst_tree if dst_tree is not None else cKDTree(dst)
    dst = np.asarray(dst, np.float64)
    start = transform(np.asarray(src, np.float64), init)
    current, step, prev, it = start, np.eye(4), None, 0
    for it in range(1, iterations + 1):
        d, j = tree.query(current, k=1)
        keep = d <= max_distance
        nn = dst[j]
        step = rigid_fit(start, nn, keep.astype(np.float64))
        current = transform(start, step)
        n = keep.sum()
        rmse = np.sqrt(((current - nn) ** 2).sum(1)[keep].sum() / n) if n else np.float64(0.0)
        if prev is not None:
            # (prev − rmse) / prev, NaN when both are 0: then ICP runs on, as the reference's does
            with np.errstate(invalid="ignore", divide="ignore"):
                rel = (prev - rmse) / prev
            if rel <= relative_rmse:
                break
        prev = rmse
    return step @ init, it


def euler_zyx_degrees(R: np.ndarray) -> np.ndarray:
    """(yaw, pitch, roll) in degrees of a rotation matrix, ZYX convention (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    yaw = np.arctan2(R[1, 0], R[0, 0])
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    return np.degrees([yaw, pitch, roll])
