"""Rigid transforms as 4x4 matrices named ``dst_SE3_src``.

A matrix named ``city_SE3_ego`` maps points expressed in the ego frame into the city frame.
Everything here is float64: ego compensation in float32 moves static points by up to a millimetre
on real Argoverse 2 poses (SPEC §1, §5). The one exception is ``precision="reference"`` of the batched
helpers, which reproduces the reference implementation's float32 arithmetic for bit-level parity with
its published outputs.
"""
from __future__ import annotations

from typing import Any, Literal

import numpy as np

# torch is imported lazily: preprocessing workers use these helpers on numpy arrays only.
ArrayOrTensor = Any

# How ego motion is applied to points: exact (float64 arithmetic, float32 result) or the reference's
# (OpenSceneFlow ``cal_pose0to1`` + ``wrap_batch_pcs``: transform rounded to float32, applied in float32).
# Validated once, by the model config's ``ego_precision`` field; the helpers here take it as given.
EgoPrecision = Literal["float64", "reference"]
EGO_PRECISIONS: tuple[str, ...] = ("float64", "reference")


def _is_tensor(x) -> bool:
    return type(x).__module__.startswith("torch")


def inverse_se3(dst_SE3_src: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them, shape (..., 4, 4)), exactly R^T and -R^T t."""
    T = np.asarray(dst_SE3_src, dtype=np.float64)
    _check_shape(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def relative_pose(world_SE3_dst: np.ndarray, world_SE3_src: np.ndarray) -> np.ndarray:
    """``dst_SE3_src = inv(world_SE3_dst) @ world_SE3_src`` in float64 (not chained over frames)."""
    return inverse_se3(world_SE3_dst) @ np.asarray(world_SE3_src, dtype=np.float64)


def transform_points(dst_SE3_src: ArrayOrTensor, points_src: ArrayOrTensor) -> ArrayOrTensor:
    """Apply a 4x4 transform to (N, 3) points. Computes in float64, returns the points' dtype."""
    if _is_tensor(points_src):
        import torch

        T = torch.as_tensor(dst_SE3_src, dtype=torch.float64, device=points_src.device)
        p = points_src.to(torch.float64)
        return (p @ T[:3, :3].T + T[:3, 3]).to(points_src.dtype)
    T = np.asarray(dst_SE3_src, dtype=np.float64)
    _check_shape(T)
    p = np.asarray(points_src)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    out = p.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64)


def ego_flow(dst_SE3_src: ArrayOrTensor, points_src: ArrayOrTensor) -> ArrayOrTensor:
    """Flow of static points under ego motion: ``T·p − p`` (computed in float64)."""
    if _is_tensor(points_src):
        import torch

        T = torch.as_tensor(dst_SE3_src, dtype=torch.float64, device=points_src.device)
        p = points_src.to(torch.float64)
        return (p @ T[:3, :3].T + T[:3, 3] - p).to(points_src.dtype)
    p = np.asarray(points_src)
    T = np.asarray(dst_SE3_src, dtype=np.float64)
    out = p.astype(np.float64) @ T[:3, :3].T + T[:3, 3] - p.astype(np.float64)
    return out.astype(p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64)


def rigidity_error(T: np.ndarray) -> float:
    """Largest deviation of a 4x4 matrix from a proper rigid transform (orthonormal R, det +1, last row)."""
    T = np.asarray(T, dtype=np.float64)
    _check_shape(T)
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    err = max(err, abs(np.linalg.det(R) - 1.0))
    err = max(err, np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max())
    return float(err)


def check_rigid(T: np.ndarray, name: str, atol: float = 1e-4) -> np.ndarray:
    """Return ``T`` as float64 or raise a ValueError naming ``name`` when it is not a rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: a pose must be a 4x4 matrix, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name}: pose contains NaN or Inf")
    err = rigidity_error(T)
    if err > atol:
        raise ValueError(
            f"{name}: pose is not a rigid transform (rotation not orthonormal or last row not "
            f"[0,0,0,1]; deviation {err:.2e} > {atol:.0e}). Pass ego→world SE(3) matrices."
        )
    return T


def quat_to_rotation(qw, qx, qy, qz) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from scalar-first unit quaternions (the AV2 convention)."""
    q = np.stack(np.broadcast_arrays(qw, qx, qy, qz), axis=-1).astype(np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def se3_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into (..., 4, 4) transforms."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def interpolate_rigid(A: np.ndarray, B: np.ndarray, w: float) -> np.ndarray:
    """The pose a fraction ``w`` from A to B: translation linear, rotation by slerp (the shorter arc) — how
    pose streams are read between their samples (bag odometry, ZOD's ego motion)."""
    from scipy.spatial.transform import Rotation, Slerp

    rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))([w]).as_matrix()[0]
    return se3_from_rt(rot, (1 - w) * A[:3, 3] + w * B[:3, 3])


def _check_shape(T: np.ndarray) -> None:
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"expected a 4x4 transform, got shape {T.shape}")


def relative_poses(world_SE3_ego, precision: EgoPrecision = "float64"):
    """``ego_t_SE3_ego_f`` (B, F, 4, 4) float64 from poses (B, F, 4, 4) ego→world, frame t the last:
    each frame directly as inv(pose_t)·pose_f (not chained); the last entry is the identity exactly.

    ``"reference"``: the reference's ``cal_pose0to1`` — inv(pose_t) built as [Rᵀ, Σ_j Rᵀ_ij·(−t_j)] in
    float64, one 4×4 product per sample and frame, then rounded to float32 (returned as float64 values of
    that rounding, so both precisions share one dtype downstream)."""
    import torch

    poses = world_SE3_ego.to(torch.float64)
    if precision == "reference":
        rel = torch.empty_like(poses)
        for b in range(poses.shape[0]):
            R, t = poses[b, -1, :3, :3], poses[b, -1, :3, 3]
            inv = torch.eye(4, dtype=torch.float64, device=poses.device)
            inv[:3, :3] = R.T
            inv[:3, 3] = (R.T * -t).sum(axis=1)
            for f in range(poses.shape[1]):
                rel[b, f] = (inv @ poses[b, f]).to(torch.float32).to(torch.float64)
    else:
        rel = torch.linalg.inv(poses[:, -1])[:, None] @ poses
    rel[:, -1] = torch.eye(4, dtype=torch.float64, device=rel.device)
    return rel


def transform_by_sample(points, offsets, T, displacement: bool = False, precision: EgoPrecision = "float64"):
    """Apply T[b] (B, 4, 4) to the rows of sample b of concatenated points (``offsets`` (B + 1,)):
    ``T·p``, or the displacement ``T·p − p``; float32 result.

    ``"float64"``: float64 arithmetic, rounded once at the end. ``"reference"``: T rounded to float32 and
    applied in float32 as the reference's ``p @ R.T + t`` (then ``− p``) computes it with a GEMM that fuses
    (MKL on Intel CPUs does; the reference fixtures' outputs have exactly these bits): per coordinate x·r₀,
    then + y·r₁ and + z·r₂ as fused multiply-adds, then + t. Spelled out (``_reference_rotate``), not
    left to torch.matmul, whose float32 rounding depends on the BLAS kernel of the machine (MKL on AMD
    CPUs does not fuse: up to ~45 % of the points differ in their last bit)."""
    import torch

    out = torch.empty_like(points, dtype=torch.float32)
    bounds = offsets.tolist()
    reference = precision == "reference"
    dtype = torch.float32 if reference else torch.float64
    for b in range(len(bounds) - 1):  # one GEMM per sample, no per-point matrices
        lo, hi = bounds[b], bounds[b + 1]
        if hi > lo:
            p = points[lo:hi].to(dtype)
            Tb = T[b].to(dtype)
            if reference:
                q = _reference_rotate(p, Tb[:3, :3]).add_(Tb[:3, 3])
            else:
                q = torch.matmul(p, Tb[:3, :3].T).add_(Tb[:3, 3])  # same bits as addmm, twice as fast on CPU
            out[lo:hi] = q.sub_(p) if displacement else q
    return out


def _reference_rotate(p, R):
    """float32 ``p @ R.T`` as a fusing GEMM rounds it: fma(z, r₂, fma(y, r₁, x·r₀)) per output coordinate."""
    acc = p[:, 0:1] * R[:, 0]
    acc = _fma_float32(p[:, 1:2], R[:, 1], acc)
    return _fma_float32(p[:, 2:3], R[:, 2], acc)


def _fma_float32(a, b, c):
    """float32 a·b + c rounded once (a true fused multiply-add), on any device and CPU.

    In float64 the product of two float32 values is exact; the sum s is rounded, but TwoSum gives its
    exact error e. Rounding s to float32 is then right except where s lies exactly halfway between two
    float32 values and e ≠ 0: there the exact sum s + e is on e's side of the halfway point."""
    import torch

    prod = a.double() * b.double()
    c = c.double()
    s = prod + c
    bb = s - prod
    e = (prod - (s - bb)) + (c - bb)
    r = s.float()
    r64 = r.double()
    toward_s = torch.where(s > r64, torch.full_like(r, float("inf")), torch.full_like(r, float("-inf")))
    other = torch.nextafter(r, toward_s)
    halfway = (r64 != s) & ((r64 + other.double()) * 0.5 == s) & (e != 0)
    if bool(halfway.any()):
        r = torch.where(halfway, torch.where(e > 0, torch.maximum(r, other), torch.minimum(r, other)), r)
    return r
