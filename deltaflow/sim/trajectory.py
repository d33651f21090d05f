"""Smooth planar trajectories (unicycle model) sampled on a fine clock, interpolated at any time.

A trajectory is given by a speed profile v(t) and a yaw-rate profile ω(t); integrating them on a
10 ms grid gives x, y, yaw. The grid divides the 100 ms frame interval, so poses at sweep times are
grid samples (no interpolation error) and constant-velocity motion is exactly linear.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TRAJECTORY_DT_S = 0.01


@dataclass
class Trajectory:
    """Poses on the clock ``times_s`` (seconds since the first sweep), city frame, yaw about +z."""

    times_s: np.ndarray   # (K,) float64, uniform step TRAJECTORY_DT_S from 0
    xy: np.ndarray        # (K, 2) float64
    yaw: np.ndarray       # (K,) float64, unwrapped

    def at(self, t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(xy (..., 2), yaw (...)) at times ``t_s``, linearly interpolated (clamped at the ends)."""
        t = np.asarray(t_s, dtype=np.float64)
        x = np.interp(t, self.times_s, self.xy[:, 0])
        y = np.interp(t, self.times_s, self.xy[:, 1])
        yaw = np.interp(t, self.times_s, self.yaw)
        return np.stack([x, y], axis=-1), yaw

    @property
    def is_static(self) -> bool:
        return bool(np.all(self.xy == self.xy[0]) and np.all(self.yaw == self.yaw[0]))

    def speed_at(self, t_s: float) -> float:
        """Speed (m/s) over the integration step that holds ``t_s``."""
        if len(self.times_s) < 2:
            return 0.0
        k = int(np.clip(np.searchsorted(self.times_s, t_s, "right") - 1, 0, len(self.times_s) - 2))
        return float(np.linalg.norm(self.xy[k + 1] - self.xy[k]) / (self.times_s[k + 1] - self.times_s[k]))

    def max_speed(self) -> float:
        step = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        return float(step.max() / TRAJECTORY_DT_S) if len(step) else 0.0


def clock(duration_s: float) -> np.ndarray:
    """The integration grid covering [0, duration_s] plus one frame of slack (for rolling shutter)."""
    n = int(round((duration_s + 0.2) / TRAJECTORY_DT_S)) + 1
    return np.arange(n) * TRAJECTORY_DT_S


def integrate(times_s: np.ndarray, xy0, yaw0: float, speed: np.ndarray, yaw_rate: np.ndarray) -> Trajectory:
    """Forward-Euler unicycle on the grid: the state at k+1 uses speed/yaw at k (exact for constant inputs)."""
    dt = TRAJECTORY_DT_S
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * dt)])
    step = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], axis=1) * dt
    xy = np.asarray(xy0, dtype=np.float64) + np.concatenate([np.zeros((1, 2)), np.cumsum(step[:-1], axis=0)])
    return Trajectory(times_s=times_s, xy=xy, yaw=yaw)


# --- speed and yaw-rate profiles -------------------------------------------------------------------

def constant(times_s: np.ndarray, value: float) -> np.ndarray:
    return np.full(len(times_s), float(value))


def stop_and_go(times_s: np.ndarray, v0: float, t_brake: float, decel: float, wait_s: float,
                accel: float) -> np.ndarray:
    """Cruise at v0, brake at ``decel`` from ``t_brake`` to a stop, wait, accelerate back to v0."""
    t = times_s
    t_stop = t_brake + v0 / decel
    t_go = t_stop + wait_s
    v = np.full(len(t), float(v0))
    v = np.where(t >= t_brake, np.maximum(v0 - decel * (t - t_brake), 0.0), v)
    v = np.where(t >= t_go, np.minimum(accel * (t - t_go), v0), v)
    return v


def window(times_s: np.ndarray, value: float, t_start: float, t_end: float, accel: float = 1.5) -> np.ndarray:
    """Trapezoid: 0 before ``t_start``, ramp up at ``accel`` to ``value``, ramp down to 0 at ``t_end``
    (a pedestrian who waits, crosses, then stands)."""
    if value <= 0.0:
        return np.zeros(len(times_s))
    up = (times_s - t_start) * accel
    down = (t_end - times_s) * accel
    return np.clip(np.minimum(up, down), 0.0, float(value))


def lane_change_yaw_rate(times_s: np.ndarray, speed: float, lateral_m: float, t_start: float,
                         duration_s: float) -> np.ndarray:
    """Two constant-turn-rate arcs (+ω then −ω, half the duration each): the heading returns to the
    lane direction and the lateral offset is ≈ ``lateral_m`` (small-angle: v·ω·D²/4)."""
    if speed <= 0.0:
        return np.zeros(len(times_s))
    omega = 4.0 * lateral_m / (speed * duration_s ** 2)
    phase = (times_s - t_start) / duration_s
    return np.where((phase >= 0.0) & (phase < 0.5), omega, np.where((phase >= 0.5) & (phase < 1.0), -omega, 0.0))
