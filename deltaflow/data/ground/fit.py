"""Ground without a map: linefit (the reference's choice for data without a map; ``linefit`` on PyPI) or a
RANSAC plane fit per frame (robust to walls, cars and outliers), chosen by ``ground_mask``.

linefit (Himmelsbach et al. 2010: line fits per angular segment, so slopes, kerbs and uneven roads
stay ground) assumes the sensor at the origin 1.73 m above the ground (its Python binding's default).
Frames in another frame (an ego frame at ground level, a sensor at another height) are shifted
vertically for it by the height of their RANSAC plane under the origin; the mask is the same rows.

Planes through 3 random points are scored by their inlier count (|distance| ≤ threshold) among the
lower half of the points (ground is the lowest large surface), keeping only near-horizontal
normals; the best plane is refined by least squares on its inliers. A point is ground when it lies
within ``threshold_m`` of the plane or below it, the same rule as the AV2 map test.
"""
from __future__ import annotations

import numpy as np


def fit_ground_plane(points: np.ndarray, threshold_m: float = 0.3, iterations: int = 200,
                     max_tilt_deg: float = 20.0, max_score_points: int = 20000, seed: int = 0) -> np.ndarray:
    """(4,) plane (a, b, c, d) with unit normal pointing up (c > 0): a·x + b·y + c·z + d = 0."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 3:
        raise ValueError(f"ground fit needs at least 3 points, got {len(p)}")
    rng = np.random.default_rng(seed)
    low = p[p[:, 2] <= np.median(p[:, 2])]
    if len(low) < 3:
        low = p
    score_pts = low if len(low) <= max_score_points else low[rng.choice(len(low), max_score_points, replace=False)]
    idx = rng.integers(0, len(low), size=(iterations, 3))
    a, b, c = low[idx[:, 0]], low[idx[:, 1]], low[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n[ok] /= norm[ok, None]
    n[n[:, 2] < 0] *= -1
    ok &= n[:, 2] >= np.cos(np.deg2rad(max_tilt_deg))
    if not ok.any():
        # Degenerate sample (e.g. every point on one line): fall back to a horizontal plane.
        return np.array([0.0, 0.0, 1.0, -float(np.median(low[:, 2]))])
    n, a = n[ok], a[ok]
    d = -(n * a).sum(axis=1)
    best = int(np.argmax(inlier_counts(score_pts, n, d, threshold_m)))
    plane = np.append(n[best], d[best])
    inliers = low[np.abs(low @ plane[:3] + plane[3]) <= threshold_m]
    if len(inliers) >= 3:  # least-squares refinement: normal = smallest singular vector
        centre = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
        if normal[2] < 0:
            normal = -normal
        if normal[2] >= np.cos(np.deg2rad(max_tilt_deg)):
            plane = np.append(normal, -normal @ centre)
    return plane


SCORE_CHUNK = 512   # points per block of the plane scores: a block's (512, K) distances stay in cache


def inlier_counts(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray, threshold_m: float) -> np.ndarray:
    """(K,) how many ``points`` lie within ``threshold_m`` of each plane (normals (K, 3), offsets (K,)).

    The distances are the products of one (P, 3) @ (3, K) matrix product, taken a block of points at a time
    into reused buffers: the whole (P, K) array, its sum and its absolute value would each stream through
    memory. A BLAS may round a row differently in a block than in the whole product (its edge kernel takes
    other rows): on 150 simulated 128k-point scans, 3 frames got a plane whose linefit mask differs in 2–7
    points from the whole-matrix version; the other sources' outputs were the same bits."""
    k = len(normals)
    counts = np.zeros(k, dtype=np.int64)
    nt = np.ascontiguousarray(normals.T)
    dist = np.empty((min(SCORE_CHUNK, len(points)), k))
    near = np.empty(dist.shape, dtype=bool)
    for start in range(0, len(points), SCORE_CHUNK):
        block = points[start:start + SCORE_CHUNK]
        e, b = dist[:len(block)], near[:len(block)]
        np.matmul(block, nt, out=e)
        e += offsets
        np.abs(e, out=e)
        np.less_equal(e, threshold_m, out=b)
        counts += b.sum(axis=0)
    return counts


def ground_mask_ransac(points: np.ndarray, threshold_m: float = 0.3, seed: int = 0, **kwargs) -> np.ndarray:
    plane = fit_ground_plane(points, threshold_m=threshold_m, seed=seed, **kwargs)
    signed = np.asarray(points, dtype=np.float64) @ plane[:3] + plane[3]
    return signed <= threshold_m  # within the band or below the plane


LINEFIT_SENSOR_HEIGHT_M = 1.73   # what the linefit binding's default parameters assume


def ground_mask_linefit(points: np.ndarray, threshold_m: float = 0.3, seed: int = 0) -> tuple[np.ndarray, str]:
    """(ground mask, method used). linefit's ground points, the frame shifted so that its ground lies
    1.73 m under the origin; where linefit finds less than half the ground the RANSAC plane finds (a
    sparse cloud: too few points per angular segment for its line fits), the plane's mask instead."""
    from linefit import ground_seg

    p = np.asarray(points, dtype=np.float64)
    plane = fit_ground_plane(p, threshold_m=threshold_m, seed=seed)
    signed = p @ plane[:3] + plane[3]
    plane_mask = signed <= threshold_m
    shifted = p.copy()
    shifted[:, 2] -= -plane[3] / plane[2] + LINEFIT_SENSOR_HEIGHT_M   # plane height under the origin → −1.73 m
    mask = np.asarray(ground_seg().run(shifted), dtype=bool)
    if mask.sum() < 0.5 * (np.abs(signed) <= threshold_m).sum():
        return plane_mask, "ransac"
    return mask, "linefit"


def ground_mask(points: np.ndarray, method: str, threshold_m: float = 0.3, seed: int = 0) -> tuple[np.ndarray, str]:
    """(ground mask, method used) of one frame by a resolved method (linefit, ransac or none); linefit
    falls back to the RANSAC plane on frames it cannot fit (see ``ground_mask_linefit``)."""
    if method == "none" or len(points) < 3:
        return np.zeros(len(points), dtype=bool), "none"
    if method == "linefit":
        return ground_mask_linefit(points, threshold_m, seed)
    if method == "ransac":
        return ground_mask_ransac(points, threshold_m, seed=seed), "ransac"
    raise ValueError(f"ground method must be linefit, ransac or none, got {method!r}")
