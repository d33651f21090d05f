import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from deltaflow.geometry import (
    check_rigid,
    ego_flow,
    inverse_se3,
    quat_to_rotation,
    relative_pose,
    se3_from_rt,
    transform_by_sample,
    transform_points,
)


def random_pose(seed):
    rng = np.random.default_rng(seed)
    return se3_from_rt(Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 50, 3))


def test_inverse_and_relative_pose():
    a, b = random_pose(0), random_pose(1)
    assert np.allclose(inverse_se3(a) @ a, np.eye(4), atol=1e-12)
    assert np.allclose(relative_pose(a, b), np.linalg.inv(a) @ b, atol=1e-12)


def test_transform_and_ego_flow_numpy_and_torch_agree():
    T = random_pose(2)
    p = np.random.default_rng(3).normal(0, 30, (100, 3)).astype(np.float32)
    expected = p.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(transform_points(T, p), expected, atol=1e-4)
    assert np.allclose(ego_flow(T, p), expected - p, atol=1e-4)
    assert torch.allclose(ego_flow(T, torch.from_numpy(p)), torch.from_numpy((expected - p).astype(np.float32)),
                          atol=1e-4)


def test_quaternion_convention_is_scalar_first():
    q = Rotation.random(5, random_state=4).as_quat()  # scipy: x, y, z, w
    R = quat_to_rotation(q[:, 3], q[:, 0], q[:, 1], q[:, 2])
    assert np.allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_check_rigid_names_the_pose():
    check_rigid(random_pose(5), "pose 0")
    bad = np.eye(4)
    bad[0, 0] = 1.5
    with pytest.raises(ValueError, match="pose 3: pose is not a rigid transform"):
        check_rigid(bad, "pose 3")
    with pytest.raises(ValueError, match="4x4"):
        check_rigid(np.eye(3), "pose 1")
    with pytest.raises(ValueError, match="NaN"):
        check_rigid(np.full((4, 4), np.nan), "pose 2")


def _exact_fma_float32(a: float, b: float, c: float) -> np.float32:
    """a·b + c in exact rationals, rounded to the nearest float32 (ties to even)."""
    from fractions import Fraction

    exact = Fraction(float(a)) * Fraction(float(b)) + Fraction(float(c))
    r = np.float32(float(exact))
    best = None
    for cand in (np.nextafter(r, np.float32(-np.inf)), r, np.nextafter(r, np.float32(np.inf))):
        d = abs(Fraction(float(cand)) - exact)
        even = (int(np.array(cand).view(np.uint32)) & 1) == 0
        if best is None or d < best[0] or (d == best[0] and even):
            best = (d, cand)
    return best[1]


def test_fma_float32_rounds_once_where_float64_would_round_twice():
    from deltaflow.geometry import _fma_float32

    u = 2.0 ** -23
    # (1 + u)(2^-24 (1 − u)) + (1 + u) = 1 + 3·2^-24 − 2^-70: just below the float32 halfway point
    # 1 + 3·2^-24, so it rounds down to 1 + u; float64 loses the 2^-70 and ties to even, up to 1 + 2u.
    a, b, c = (torch.tensor([v], dtype=torch.float32) for v in (1 + u, 2.0 ** -24 * (1 - u), 1 + u))
    assert float((a.double() * b.double() + c.double()).float()) == 1 + 2 * u        # the naive rounding
    assert float(_fma_float32(a, b, c)) == 1 + u
    assert float(_fma_float32(-a, b, -c)) == -(1 + u)                                 # the other side
    rng = np.random.default_rng(0)
    x = rng.normal(0, 30, (3, 4000)).astype(np.float32)
    x[2, :2000] = -(x[0, :2000] * x[1, :2000])                                        # cancellations
    got = _fma_float32(*(torch.from_numpy(v) for v in x)).numpy()
    want = np.array([_exact_fma_float32(*col) for col in x.T])
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_reference_precision_is_the_fused_chain_not_the_machines_gemm():
    """x·r₀, then fused + y·r₁ and + z·r₂, then + t, in float32, whatever BLAS this machine has."""
    rng = np.random.default_rng(1)
    p = rng.normal(0, 20, (500, 3)).astype(np.float32)
    T = random_pose(3).astype(np.float32).astype(np.float64)
    got = transform_by_sample(torch.from_numpy(p), torch.tensor([0, 500]), torch.from_numpy(T)[None],
                              precision="reference").numpy()
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    want = np.empty_like(p)
    for i in range(500):
        for j in range(3):
            acc = np.float32(p[i, 0] * R[j, 0])
            acc = _exact_fma_float32(p[i, 1], R[j, 1], acc)
            acc = _exact_fma_float32(p[i, 2], R[j, 2], acc)
            want[i, j] = np.float32(acc + t[j])
    assert np.array_equal(got, want)
