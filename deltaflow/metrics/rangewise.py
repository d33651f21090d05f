"""Range-wise EPE: SSF's distance buckets (OpenSceneFlow ``evaluate_ssf`` / ``compute_ssf_metrics``).

SSF (Khoche et al., 2025) scores long-range scene flow by how far a point is from the sensor, so that a
method's error beyond the 35 m of the AV2 metrics shows. The definition, as the reference writes it:

- points: every scored point (``mask ∧ is_valid``), at **every distance**: there is no 35 m cut here (the
  reference's evaluation run passes every point whose flow is valid, with no eval mask: ``deltaflow eval
  --mask all``; its validation during training passes the non-ground points in the grid);
- distance = the L2 norm of the point's x, y, z in the ego frame of sweep t;
- flows are residual (ego motion removed from prediction and ground truth alike);
- a point is **dynamic** when its ground-truth residual speed is ≥ 1.4 m/s (a walking pedestrian),
  i.e. ‖gt residual‖ · 10 ≥ 1.4 at the 10 Hz the reference assumes: ``DYNAMIC_SPEED_M_PER_FRAME`` = 0.14;
- buckets [0, 35), [35, 50), [50, 75), [75, 100), [100, ∞) m; per bucket and motion (Static, Dynamic)
  the mean EPE over all frames' points (the reference's per-frame means merged with count weights:
  kept here as float64 sums and counts), the mean distance and the count;
- "Mean" per motion = nanmean over the five buckets (an empty bucket is NaN and left out).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

RANGE_EDGES_M = (0.0, 35.0, 50.0, 75.0, 100.0, math.inf)
RANGE_BUCKETS = tuple(f"{int(lo)}-{'inf' if math.isinf(hi) else int(hi)}"
                      for lo, hi in zip(RANGE_EDGES_M, RANGE_EDGES_M[1:]))
DYNAMIC_SPEED_M_S = 1.4
REFERENCE_FRAME_RATE_HZ = 10.0
DYNAMIC_SPEED_M_PER_FRAME = DYNAMIC_SPEED_M_S / REFERENCE_FRAME_RATE_HZ
MOTIONS = ("Static", "Dynamic")


def range_bucket(distance: np.ndarray) -> np.ndarray:
    """Bucket index of each distance: i with edges[i] ≤ d < edges[i+1]."""
    return np.searchsorted(np.asarray(RANGE_EDGES_M), distance, side="right") - 1


@dataclass
class RangewiseAccumulator:
    """(2 motions × 5 range buckets) float64 EPE and distance sums, int64 counts."""

    epe_sum: np.ndarray = field(default_factory=lambda: np.zeros((len(MOTIONS), len(RANGE_BUCKETS))))
    distance_sum: np.ndarray = field(default_factory=lambda: np.zeros((len(MOTIONS), len(RANGE_BUCKETS))))
    count: np.ndarray = field(default_factory=lambda: np.zeros((len(MOTIONS), len(RANGE_BUCKETS)), dtype=np.int64))

    def add_errors(self, epe: np.ndarray, gt_residual_speed: np.ndarray, distance: np.ndarray) -> None:
        """One frame's scored points: per-point EPE, ‖gt residual‖ (m/frame) and distance (m)."""
        motion = (gt_residual_speed * REFERENCE_FRAME_RATE_HZ >= DYNAMIC_SPEED_M_S).astype(np.int64)
        cell = motion * len(RANGE_BUCKETS) + range_bucket(distance)
        size = self.count.size
        self.count += np.bincount(cell, minlength=size).reshape(self.count.shape)
        self.epe_sum += np.bincount(cell, weights=epe, minlength=size).reshape(self.epe_sum.shape)
        self.distance_sum += np.bincount(cell, weights=distance, minlength=size).reshape(self.distance_sum.shape)

    def merge(self, other: "RangewiseAccumulator") -> None:
        self.epe_sum += other.epe_sum
        self.distance_sum += other.distance_sum
        self.count += other.count

    def summary(self) -> dict:
        """{"Static"|"Dynamic": {bucket: mean EPE, "Mean": nanmean}, "count": {motion: {bucket: n}},
        "mean_distance": {motion: {bucket: m}}, "buckets": names}; NaN where a bucket is empty."""
        with np.errstate(invalid="ignore", divide="ignore"):
            epe = np.where(self.count > 0, self.epe_sum / self.count, np.nan)
            dist = np.where(self.count > 0, self.distance_sum / self.count, np.nan)
        res: dict = {"buckets": list(RANGE_BUCKETS), "dynamic_speed_m_s": DYNAMIC_SPEED_M_S}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=RuntimeWarning)   # nanmean of all-NaN → NaN
            for i, motion in enumerate(MOTIONS):
                res[motion] = {**{b: float(epe[i, j]) for j, b in enumerate(RANGE_BUCKETS)},
                               "Mean": float(np.nanmean(epe[i]))}
        res["count"] = {m: {b: int(self.count[i, j]) for j, b in enumerate(RANGE_BUCKETS)} for i, m in enumerate(MOTIONS)}
        res["mean_distance"] = {m: {b: float(dist[i, j]) for j, b in enumerate(RANGE_BUCKETS)}
                                for i, m in enumerate(MOTIONS)}
        return res
