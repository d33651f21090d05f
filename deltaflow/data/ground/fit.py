"""Ground without a map: linefit (the reference's choice for data without a map; ``linefit`` on PyPI) or a
RANSAC plane fit per frame (robust to walls, cars and outliers), chosen by ``ground_mask``.

linefit (Himmelsbach et al. 2010: line fits per angular segment, so slopes, kerbs and uneven roads
stay ground) expects the sensor at the origin, above the ground by a set height; every frame (an ego
frame at ground level, a sensor at any height) is shifted vertically so that its RANSAC plane lies
1.73 m under the origin, as the reference's sensor frames do; the mask is the same rows. Its parameters
and the one thread it runs on: ``linefit_segmenter``.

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
    if len(inliers) >= 3:  # least-squares refinement: normal = the scatter matrix's smallest eigenvector
        centre = inliers.mean(axis=0)
        centred = inliers - centre
        normal = np.linalg.eigh(centred.T @ centred)[1][:, 0]   # = the smallest singular vector, 4× faster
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
    nt = np.ascontiguousarray(normals.T)
    dist = np.empty((min(SCORE_CHUNK, len(points)), k))
    near = np.empty(dist.shape, dtype=bool)
    tally = np.zeros(dist.shape, dtype=np.uint32)   # per row of a block; summed once at the end
    for start in range(0, len(points), SCORE_CHUNK):
        block = points[start:start + SCORE_CHUNK]
        e, b = dist[:len(block)], near[:len(block)]
        np.matmul(block, nt, out=e)
        e += offsets
        np.abs(e, out=e)
        np.less_equal(e, threshold_m, out=b)
        tally[:len(block)] += b
    return tally.sum(axis=0, dtype=np.int64)


def ground_mask_ransac(points: np.ndarray, threshold_m: float = 0.3, seed: int = 0, **kwargs) -> np.ndarray:
    plane = fit_ground_plane(points, threshold_m=threshold_m, seed=seed, **kwargs)
    signed = np.asarray(points, dtype=np.float64) @ plane[:3] + plane[3]
    return signed <= threshold_m  # within the band or below the plane


LINEFIT_GROUND_DEPTH_M = 1.73   # each frame's plane, under the origin: 0.05 m below the default parameters' 1.68 m


def ground_mask_linefit(points: np.ndarray, threshold_m: float = 0.3, seed: int = 0) -> tuple[np.ndarray, str]:
    """(ground mask, method used). linefit's ground points (its default parameters), the frame shifted so
    that its RANSAC plane lies 1.73 m under the origin; where linefit finds less than half the ground the
    plane finds (a sparse cloud: too few points per angular segment for its line fits), the plane's mask."""
    from deltaflow.data.ground.linefit_segmenter import linefit_ground

    p = np.asarray(points, dtype=np.float64)
    plane = fit_ground_plane(p, threshold_m=threshold_m, seed=seed)
    signed = p @ plane[:3] + plane[3]
    plane_mask = signed <= threshold_m
    shifted = p.copy()
    shifted[:, 2] -= -plane[3] / plane[2] + LINEFIT_GROUND_DEPTH_M   # the plane's height under the origin → −1.73 m
    mask = linefit_ground(shifted)
    if mask.sum() < 0.5 * (np.abs(signed) <= threshold_m).sum():
        return plane_mask, "ransac"
    return mask, "linefit"


def ground_mask(points: np.ndarray, method: str, threshold_m: float = 0.3, seed: int = 0,
                linefit_params: str = "default") -> tuple[np.ndarray, str]:
    """(ground mask, method used) of one frame by a resolved method (linefit, ransac or none). linefit with
    its default parameters: on the frame shifted to its RANSAC plane, falling back to the plane on frames it
    cannot fit (``ground_mask_linefit``); with a dataset's parameters (``linefit_segmenter``): the reference's
    rule for that dataset, linefit on the points as given (its sensor or ego frame), nothing else."""
    if method == "none" or len(points) < 3:
        return np.zeros(len(points), dtype=bool), "none"
    if method == "linefit":
        if linefit_params == "default":
            return ground_mask_linefit(points, threshold_m, seed)
        from deltaflow.data.ground.linefit_segmenter import linefit_ground

        return linefit_ground(points, linefit_params), "linefit"
    if method == "ransac":
        return ground_mask_ransac(points, threshold_m, seed=seed), "ransac"
    raise ValueError(f"ground method must be linefit, ransac or none, got {method!r}")
