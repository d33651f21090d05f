"""Moving-object segmentation and static EPE on real scans whose moving points have no flow label
(SemanticKITTI: ``schema.MOVING_MASK``).

* **Moving IoU** (LiDAR-MOS convention, Chen et al. 2021): points are moving or non-moving; a point is
  predicted moving when its predicted flow minus the ego-motion flow is at least ``threshold_m`` per
  frame (0.05 m: 0.5 m/s at 10 Hz, the AV2 dynamic threshold). IoU = TP / (TP + FP + FN) of the moving
  class, counted over every scored point of every frame (not averaged per frame), as the MOS
  benchmark does. Scored points: the run's mask (eval mask, non-ground or all) ∧ labelled (valid, or
  moving).
* **Static EPE**: mean ‖pred − gt‖ over the scored valid points that are not moving, whose ground truth
  is the ego-motion flow: how much motion a method invents on static structure, in metres per frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MOVING_THRESHOLD_M = 0.05


@dataclass
class MovingAccumulator:
    threshold_m: float = MOVING_THRESHOLD_M
    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0
    static_epe_sum: float = 0.0
    static_points: int = 0
    frames: int = 0

    def add(self, residual_speed: np.ndarray, gt_moving: np.ndarray, static_epe: np.ndarray) -> None:
        """One frame: ``residual_speed`` (M,) ‖pred − ego flow‖ and ``gt_moving`` (M,) bool of its scored
        labelled points; ``static_epe`` the EPE of its scored static points."""
        pred = residual_speed >= self.threshold_m
        self.tp += int(np.count_nonzero(pred & gt_moving))
        self.fp += int(np.count_nonzero(pred & ~gt_moving))
        self.fn += int(np.count_nonzero(~pred & gt_moving))
        self.tn += int(np.count_nonzero(~pred & ~gt_moving))
        self.static_epe_sum += float(np.sum(static_epe, dtype=np.float64))
        self.static_points += int(len(static_epe))
        self.frames += 1

    def merge(self, other: "MovingAccumulator") -> None:
        if other.threshold_m != self.threshold_m:
            raise ValueError("cannot merge moving-object figures of different thresholds")
        for k in ("tp", "fp", "fn", "tn", "static_epe_sum", "static_points", "frames"):
            setattr(self, k, getattr(self, k) + getattr(other, k))

    def summary(self) -> dict:
        """IoU, precision, recall of the moving class; static EPE (m); counts. NaN where undefined."""
        ratio = lambda a, b: float(a / b) if b > 0 else float("nan")  # noqa: E731
        return {"IoU": ratio(self.tp, self.tp + self.fp + self.fn), "precision": ratio(self.tp, self.tp + self.fp),
                "recall": ratio(self.tp, self.tp + self.fn),
                "static_EPE": ratio(self.static_epe_sum, self.static_points),
                "TP": self.tp, "FP": self.fp, "FN": self.fn, "TN": self.tn, "moving_points": self.tp + self.fn,
                "static_points": self.static_points, "frames": self.frames, "threshold_m": self.threshold_m}
