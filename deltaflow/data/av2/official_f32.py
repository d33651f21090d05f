"""The official av2 loader's float32 pose arithmetic, reproduced in numpy (no torch/kornia needed).

av2 0.3.6 builds each ``city_SE3_ego`` as a float32 kornia ``Se3`` (unit quaternion + translation)
and composes them in float32: ``ego1_SE3_ego0 = inv(city_SE3_ego1) * city_SE3_ego0``. With city
translations of kilometres this loses up to ~0.8 mm against float64 (SPEC §5), so GT labels that
must equal the official ones are computed with these exact operations, in the same order. The
model's own ego compensation never uses this module (it stays float64).
"""
from __future__ import annotations

import numpy as np

# float32 elementwise arithmetic is IEEE-exact in numpy and torch alike, so writing kornia's
# operations in numpy (same formulas, same order) gives its bits without importing torch/kornia.
f32 = np.float32


def _fms(a, b, c, d) -> np.float32:
    """``a·b − c·d`` with the first product fused (an FMA), as torch's CPU cross-product kernel
    computes it on x86-64 with FMA (the official ego motion of the sample is bit-equal to this; the
    unfused form is 1 ulp ≈ 0.5 mm off). The float32 product a·b is exact in float64, so one float64
    subtraction and one rounding reproduce the FMA (barring a rare double rounding)."""
    return np.float32(np.float64(a) * np.float64(b) - np.float64(np.float32(c * d)))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([_fms(a[1], b[2], a[2], b[1]), _fms(a[2], b[0], a[0], b[2]), _fms(a[0], b[1], a[1], b[0])],
                    dtype=f32)


def _dot3(a: np.ndarray, b: np.ndarray) -> np.float32:
    p = a * b
    return (p[0] + p[1]) + p[2]  # torch's sum over 3 elements, left to right


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (4,) wxyz quaternions, in kornia's operation order."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    w = aw * bw - _dot3(av, bv)
    v = (aw * bv + bw * av) + _cross(av, bv)
    return np.concatenate(([w], v)).astype(f32)


def _conj(q: np.ndarray) -> np.ndarray:
    return np.concatenate((q[:1], -q[1:])).astype(f32)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q * (0, v) * conj(q)`` (kornia's So3 * vector)."""
    qv = np.concatenate(([f32(0.0)], v)).astype(f32)
    return _qmul(_qmul(q, qv), _conj(q))[1:]


def _matrix(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) float32 matrix of (q, t), with kornia's So3.matrix formula."""
    w, x, y, z = q
    one, two = f32(1.0), f32(2.0)
    R = np.array([
        [one - two * y**2 - two * z**2, two * x * y - two * z * w, two * x * z + two * y * w],
        [two * x * y + two * z * w, one - two * x**2 - two * z**2, two * y * z - two * x * w],
        [two * x * z - two * y * w, two * y * z + two * x * w, one - two * x**2 - two * y**2],
    ], dtype=f32)
    T = np.zeros((4, 4), dtype=f32)
    T[:3, :3] = R
    T[:3, 3] = t
    T[3, 3] = one
    return T


def _qt(quat_wxyz: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # av2 reads the float64 columns and casts them to float32 (av2.torch.structures.utils.SE3_from_frame).
    return np.asarray(quat_wxyz, dtype=np.float64).astype(f32), np.asarray(translation, dtype=np.float64).astype(f32)


def city_SE3_ego_f32(quat_wxyz: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) float32 matrix av2 uses for ``city_SE3_ego`` (e.g. for the map ground test)."""
    return _matrix(*_qt(quat_wxyz, translation))


def ego1_SE3_ego0_f32(quat0: np.ndarray, t0: np.ndarray, quat1: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """(4, 4) float32 ``inv(city_SE3_ego1) * city_SE3_ego0`` exactly as av2's loader computes it."""
    q0, tr0 = _qt(quat0, t0)
    q1, tr1 = _qt(quat1, t1)
    q1_inv = _conj(q1)
    t1_inv = _rotate(q1_inv, f32(-1.0) * tr1)      # Se3.inverse
    q = _qmul(q1_inv, q0)                          # Se3._mul_se3
    t = t1_inv + _rotate(q1_inv, tr0)
    return _matrix(q, t)


def transform_points_f32(dst_SE3_src_f32: np.ndarray, points: np.ndarray) -> np.ndarray:
    """kornia.transform_points in float32 (homogeneous points times the transposed matrix), evaluated
    in a fixed, platform-independent order.

    av2 runs this product through the platform's float32 matmul, whose summation order varies with
    the BLAS kernel; a result one ulp apart moves a point across a 0.3 m raster cell. The official
    labels (the av2 unit-test ``flow_labels.feather`` and ``reference_frame.npz``) equal a
    two-accumulator kernel, ``(x·r0 + z·r2) + (y·r1 + t)``, on every point of the sample, while
    ``torch.bmm`` on a CPU without it differs on one ground point in 99,229. Elementwise float32
    numpy arithmetic is IEEE-exact, so this order gives the same bits everywhere.
    """
    T = np.asarray(dst_SE3_src_f32, dtype=np.float32)
    p = np.asarray(points, dtype=np.float32)
    x, y, z = (np.ascontiguousarray(p[:, k]) for k in range(3))
    out = np.empty((len(p), 3), dtype=np.float32)
    for k in range(3):   # one output column at a time: 1-D float32 operations, the same bits as (N, 3) ones
        out[:, k] = (x * T[k, 0] + z * T[k, 2]) + (y * T[k, 1] + T[k, 3])
    # kornia then divides by (w + 1e-8) with w == 1 for a rigid transform: 1 + 1e-8 == 1 in float32.
    return out
