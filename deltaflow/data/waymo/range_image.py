"""Waymo range-image geometry in numpy, as the official ``range_image_utils`` defines it.

A range image is H rows × W columns. Row 0 is the highest beam: the calibration lists
``beam_inclinations`` ascending, so row r has inclination ``beam_inclinations[H - 1 - r]``. Column c
looks along the vehicle-frame azimuth ``π − 2π (c + 0.5) / W`` (column 0 faces backwards, columns turn
clockwise seen from above); in the sensor frame that is ``az(c) = π − 2π (c + 0.5) / W − az_corr``
with ``az_corr = atan2(E[1, 0], E[0, 0])`` of the extrinsic E (vehicle_SE3_sensor). A pixel of range
r is the sensor-frame point r·(cos i cos az, cos i sin az, sin i), moved to the vehicle frame by E.
For the TOP LiDAR each pixel also has a pose (roll, pitch, yaw, x, y, z: vehicle → world at its
firing time, 3-2-1 Euler angles); the point is taken to the world with it and back into the vehicle
frame of the frame pose (rolling-shutter compensation).
"""
from __future__ import annotations

import numpy as np


def row_inclinations(beam_inclinations: np.ndarray) -> np.ndarray:
    """(H,) inclination of each range-image row (row 0 = highest)."""
    return np.asarray(beam_inclinations, dtype=np.float64)[::-1]


def azimuth_correction(extrinsic: np.ndarray) -> float:
    return float(np.arctan2(extrinsic[1, 0], extrinsic[0, 0]))


def column_azimuths(width: int, extrinsic: np.ndarray) -> np.ndarray:
    """(W,) sensor-frame azimuth of each column."""
    c = np.arange(width, dtype=np.float64)
    return np.pi - 2.0 * np.pi * (c + 0.5) / width - azimuth_correction(extrinsic)


def pixel_columns(azimuth_sensor: np.ndarray, width: int, extrinsic: np.ndarray) -> np.ndarray:
    """Fractional column of sensor-frame azimuths (the inverse of ``column_azimuths``, mod W)."""
    c = (np.pi - azimuth_sensor - azimuth_correction(extrinsic)) * width / (2.0 * np.pi) - 0.5
    return np.mod(c, width)


def euler_pose_matrices(pose6: np.ndarray) -> np.ndarray:
    """(..., 6) roll, pitch, yaw, x, y, z → (..., 4, 4), R = Rz(yaw) · Ry(pitch) · Rx(roll)."""
    p = np.asarray(pose6, dtype=np.float64)
    cr, sr = np.cos(p[..., 0]), np.sin(p[..., 0])
    cp, sp = np.cos(p[..., 1]), np.sin(p[..., 1])
    cy, sy = np.cos(p[..., 2]), np.sin(p[..., 2])
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    T[..., 2, 0], T[..., 2, 1], T[..., 2, 2] = -sp, cp * sr, cp * cr
    T[..., :3, 3] = p[..., 3:6]
    T[..., 3, 3] = 1.0
    return T


def pose_to_euler(T: np.ndarray) -> np.ndarray:
    """(4, 4) → (6,) roll, pitch, yaw, x, y, z (the inverse of ``euler_pose_matrices``)."""
    R = T[:3, :3]
    yaw = np.arctan2(R[1, 0], R[0, 0])
    pitch = np.arcsin(-np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    return np.array([roll, pitch, yaw, T[0, 3], T[1, 3], T[2, 3]])


def apply_rigid(T: np.ndarray, points: np.ndarray, inverse: bool = False) -> np.ndarray:
    """(N, 3) float64 T·p (or T⁻¹·p) by elementwise products, one output column at a time: a (N, 3) @
    (3, 3) BLAS product is up to 8× slower when other processes hold the cores (its threads wait on each
    other), and (N, 1) × (3,) broadcasts are several times slower than 1-D operations; the sums are
    taken in the order ((x·r₀ + y·r₁) + z·r₂) + t either way."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    x, y, z = (p[:, k] - t[k] for k in range(3)) if inverse else (np.ascontiguousarray(p[:, k]) for k in range(3))
    out = np.empty((len(p), 3))
    for k in range(3):
        if inverse:
            out[:, k] = x * R[0, k] + y * R[1, k] + z * R[2, k]
        else:
            out[:, k] = x * R[k, 0] + y * R[k, 1] + z * R[k, 2] + t[k]
    return out


def pixel_points(rows: np.ndarray, cols: np.ndarray, ranges: np.ndarray, beam_inclinations: np.ndarray,
                 width: int, extrinsic: np.ndarray, pixel_pose: np.ndarray | None = None,
                 frame_pose: np.ndarray | None = None, column_pose: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float64 vehicle-frame points of the pixels (rows, cols) with these ranges.

    ``pixel_pose`` (N, 6) and ``frame_pose`` (4, 4) apply the per-pixel pose compensation;
    ``column_pose`` (W, 6) is the same where every pixel of a column has its column's pose (what
    ``frame_from_arrays`` finds in the pose image): the matrices are then made once per column, not
    once per pixel, with the same arithmetic, so the points are the same bits."""
    incl = row_inclinations(beam_inclinations)
    az = column_azimuths(width, extrinsic)
    r = np.asarray(ranges, dtype=np.float64)
    ci = np.cos(incl)[rows]                       # per row and per column, then per pixel: the same values
    p_sensor = np.stack([r * ci * np.cos(az)[cols], r * ci * np.sin(az)[cols], r * np.sin(incl)[rows]], axis=-1)
    p = apply_rigid(extrinsic, p_sensor)
    if column_pose is not None:
        T = euler_pose_matrices(column_pose)                           # (W, 4, 4) vehicle(t_column) → world
        world = np.empty_like(p)
        for k in range(3):    # the sums of the per-pixel form below, in its order
            world[:, k] = (T[:, k, 0][cols] * p[:, 0] + T[:, k, 1][cols] * p[:, 1] + T[:, k, 2][cols] * p[:, 2]
                           + T[:, k, 3][cols])
        return apply_rigid(frame_pose, world, inverse=True)
    if pixel_pose is not None:
        T = euler_pose_matrices(pixel_pose)                            # (N, 4, 4) vehicle(t_pixel) → world
        world = (T[:, :3, 0] * p[:, 0:1] + T[:, :3, 1] * p[:, 1:2] + T[:, :3, 2] * p[:, 2:3]) + T[:, :3, 3]
        p = apply_rigid(frame_pose, world, inverse=True)               # world → vehicle frame of the frame pose
    return p
