"""Rigid fit, ICP and Euler angles against hand-built motions."""
import numpy as np
import pytest

from deltaflow.ops.rigid_registration import euler_zyx_degrees, icp, rigid_fit, transform


def rot(yaw=0.0, pitch=0.0, roll=0.0):
    """Rz(yaw) Ry(pitch) Rx(roll), degrees."""
    y, p, r = np.radians([yaw, pitch, roll])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    return Rz @ Ry @ Rx


def motion(yaw, t, pitch=0.0, roll=0.0):
    T = np.eye(4)
    T[:3, :3] = rot(yaw, pitch, roll)
    T[:3, 3] = t
    return T


def box_surface(n, size=(4.0, 1.8, 1.5), seed=0):
    """Points on the faces of a box (a car-like rigid object with corners ICP can lock onto)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.where(rng.random(n) < 0.5, -0.5, 0.5) * np.asarray(size)[face]
    return p


def test_rigid_fit_recovers_an_exact_motion_and_never_reflects():
    src = box_surface(200)
    T = motion(12.0, [1.0, -0.5, 0.1], pitch=2.0, roll=-1.0)
    assert np.allclose(rigid_fit(src, transform(src, T)), T, atol=1e-10)
    mirrored = src * [1, 1, -1]                  # the best orthogonal map is a reflection: refused
    R = rigid_fit(src, mirrored)[:3, :3]
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.array_equal(rigid_fit(src, src + 1, np.zeros(len(src))), np.eye(4))   # no weight: identity
    # weights: the pairs of weight 0 (here outliers) do not pull the fit
    dst = transform(src, T)
    dst[:20] += 50.0
    w = np.ones(len(src))
    w[:20] = 0
    assert np.allclose(rigid_fit(src, dst, w), T, atol=1e-10)


def test_icp_converges_from_a_close_start_and_keeps_the_start_without_correspondences():
    src = box_surface(2000)
    T = motion(3.0, [0.05, 0.03, 0.0])
    dst = transform(src, T)
    est, iterations = icp(src, dst, np.eye(4), max_distance=0.1)
    assert np.allclose(est, T, atol=1e-6) and 1 < iterations < 100
    far = dst + [10.0, 0, 0]                     # nothing within 0.1 m: the start is the answer
    est, iterations = icp(src, far, np.eye(4), max_distance=0.1)
    assert np.array_equal(est, np.eye(4)) and iterations == 100


def test_euler_zyx_degrees_of_a_composed_rotation():
    assert euler_zyx_degrees(rot(30.0, 5.0, -3.0)) == pytest.approx([30.0, 5.0, -3.0])
    assert euler_zyx_degrees(np.eye(3)) == pytest.approx([0, 0, 0])
