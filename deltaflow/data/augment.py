"""Training augmentations (SPEC §4), seeded, applied to a whole multi-frame sample.

* Height offset: with probability ``height_offset_p`` one z offset dz ~ U[range] is added to the
  points of every frame (paper U[0.5, 2.0] m; the reference draws U[−0.5, 2.0]). Poses become
  ``world_SE3_ego · Tz(−dz)`` so that ego motion applied to the shifted points gives exactly the
  same ego flow (the reference leaves poses alone, which adds (R − I)·dz).
* Flips: with probability ``flip_x_p`` (``flip_y_p``) x (y) of all points and flows is negated and
  every pose's column is reflected, ``world_SE3_ego · S``. Relative poses S·T·S stay proper rotations
  and ego flow stays consistent; the absolute poses are reflections (det −1) by design.
* Yaw rotation (ours, off by default; the reference has none): with probability ``rotate_z_p`` every
  frame's points, and the flows, are turned by one angle θ ~ U[−``rotate_z_max_deg``, +…] about the
  ego z axis, and every pose becomes ``world_SE3_ego · Rz(−θ)``; relative poses become Rz·T·Rz⁻¹, so ego
  flow stays consistent. It shows the network motion in every direction (a street's traffic runs
  along one axis; cross traffic is rare).
* Jitter: optional N(0, σ²) noise on every point (reference σ = 0.01 m; off by default). Labels
  are not changed, as in the reference.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from pydantic import Field, model_validator

from deltaflow.config import StrictModel
from deltaflow.data.batch import SceneFlowSample


class AugmentConfig(StrictModel):
    height_offset_p: float = Field(0.8, ge=0.0, le=1.0)
    height_offset_range_m: tuple[float, float] = (0.5, 2.0)
    flip_x_p: float = Field(0.2, ge=0.0, le=1.0)
    flip_y_p: float = Field(0.2, ge=0.0, le=1.0)
    rotate_z_p: float = Field(0.0, ge=0.0, le=1.0)
    rotate_z_max_deg: float = Field(180.0, ge=0.0, le=180.0)
    jitter_sigma_m: float = Field(0.0, ge=0.0)

    @model_validator(mode="after")
    def _check_range(self) -> "AugmentConfig":
        lo, hi = self.height_offset_range_m
        if lo > hi:
            raise ValueError(f"height_offset_range_m must be (low, high) with low <= high, got {self.height_offset_range_m}")
        return self


def augment_sample(sample: SceneFlowSample, cfg: AugmentConfig, rng: np.random.Generator) -> SceneFlowSample:
    """A new sample with the augmentations applied (the input is not modified)."""
    # Draw every random number in a fixed order so a seed gives the same sample whatever is enabled.
    u_height, u_fx, u_fy = rng.random(3)
    dz = rng.uniform(*cfg.height_offset_range_m)
    dz = dz if u_height < cfg.height_offset_p else 0.0
    sign = np.array([-1.0 if u_fx < cfg.flip_x_p else 1.0, -1.0 if u_fy < cfg.flip_y_p else 1.0, 1.0])
    u_rot, theta = rng.random(), np.deg2rad(rng.uniform(-cfg.rotate_z_max_deg, cfg.rotate_z_max_deg))
    theta = theta if u_rot < cfg.rotate_z_p else 0.0

    c, s_ = np.cos(theta), np.sin(theta)
    L = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag(sign)   # flip, then turn
    M = np.eye(4)
    M[:3, :3] = L
    M[2, 3] = dz
    pose_fix = np.linalg.inv(M)  # p' = L p + dz·e_z  ⇔  world_SE3_ego' = world_SE3_ego · M⁻¹
    frames = []
    for f in sample.frames:
        pts = f.points.astype(np.float64) @ L.T
        pts[:, 2] += dz
        if cfg.jitter_sigma_m > 0:
            pts += rng.normal(0.0, cfg.jitter_sigma_m, size=pts.shape)
        frames.append(replace(f, points=pts.astype(np.float32), pose=f.pose @ pose_fix))
    labels = sample.labels
    if labels is not None:
        labels = replace(labels, flow_total=(labels.flow_total.astype(np.float64) @ L.T).astype(np.float32))
    return replace(sample, frames=frames, labels=labels)


