"""Ground points of a frame, in one package: fitted per frame (:mod:`.fit`: linefit, a RANSAC plane) or
looked up in a height raster (:mod:`.raster`: the AV2 map, ZeroFlow-layout Waymo rasters).

Every log records the ground method actually used (``GroundTally.describe``: the file attribute
``ground_method`` and the summaries), not only the one asked for: linefit falls back to the RANSAC plane
on frames it cannot fit, and on sparse clouds that is every frame.
"""
from __future__ import annotations

import importlib.util
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from deltaflow.data.ground.fit import ground_mask

GROUND_METHODS = ("auto", "linefit", "ransac", "none")


def linefit_available() -> bool:
    return importlib.util.find_spec("linefit") is not None


def resolve_ground_method(method: str) -> str:
    """``auto`` → linefit when it is installed, else the RANSAC plane."""
    if method not in GROUND_METHODS:
        raise ValueError(f"ground must be one of {', '.join(GROUND_METHODS)}, got {method!r}")
    if method == "auto":
        return "linefit" if linefit_available() else "ransac"
    if method == "linefit" and not linefit_available():
        raise ValueError("ground 'linefit' needs the linefit package: pip install linefit (or use --ground ransac)")
    return method


@dataclass
class GroundFit:
    """The per-frame fit of a log: a resolved method (linefit, ransac, none) and its threshold. ``vary_seed``:
    frame i's RANSAC seed is ``seed + i`` (the one-log readers), else ``seed`` (Waymo, nuScenes).
    ``linefit_params``: ``default`` (deltaflow places each frame's ground for linefit), or a dataset's name
    (the reference's parameters for it, linefit run on the points as the reference holds them: a frame's
    ``frame_SE3_points`` moves them there, e.g. nuScenes' LIDAR_TOP frame). ``below_m``: points lower than
    this in that frame are ground too (the reference's TruckScenes and nuScenes rules)."""

    method: str
    threshold_m: float = 0.3
    seed: int = 0
    vary_seed: bool = True
    linefit_params: str = "default"
    below_m: float | None = None

    def mask(self, points: np.ndarray, i: int, frame_SE3_points: np.ndarray | None = None) -> tuple[np.ndarray, str]:
        if frame_SE3_points is not None:
            from deltaflow.geometry import transform_points

            points = transform_points(frame_SE3_points, np.asarray(points, dtype=np.float64))
        gm, used = ground_mask(points, self.method, self.threshold_m,
                               seed=self.seed + i if self.vary_seed else self.seed, linefit_params=self.linefit_params)
        if self.below_m is not None:
            gm = gm | (np.asarray(points)[:, 2] < self.below_m)
        return gm, used


@dataclass
class GroundTally:
    """Which method gave each frame's ground: what a log records as its ground method."""

    counts: Counter = field(default_factory=Counter)

    def add(self, used: str) -> None:
        self.counts[used] += 1

    def describe(self) -> str:
        """The one description string: the method when every frame used it, else the method of most
        frames and what served the others, e.g. ``linefit (RANSAC plane on 2 of 5 frames linefit could
        not fit)`` or ``ransac (linefit on 1 of 5 frames)``."""
        if len(self.counts) <= 1:
            return next(iter(self.counts), "none")
        n = sum(self.counts.values())
        main = max(self.counts, key=lambda m: (self.counts[m], m == "linefit", m))   # a tie: linefit first
        parts = []
        for m, k in sorted(self.counts.items()):
            if m == main:
                continue
            if m == "ransac" and "linefit" in self.counts:
                parts.append(f"RANSAC plane on {k} of {n} frames linefit could not fit")
            elif m == "none":
                parts.append(f"no ground on {k} of {n} frames (under 3 points)")
            else:
                parts.append(f"{m} on {k} of {n} frames")
        return f"{main} ({'; '.join(parts)})"
