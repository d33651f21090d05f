"""The synthetic world: a ground plane, static structures, agents with trajectories, and the ego.

Everything is in the city frame (metres, z up). Agents and static structures are upright
(yaw-only) boxes or vertical cylinders; vehicles are unions of boxes (``vehicle_shapes``: a car's
body and cabin; a truck's cab, cargo box and wheels; a bus's arches, pillars and glass). The
ground is a gently sloped plane, so the map's ground-height raster is exact up to its cell size. The
ego body rests on that plane and pitches and rolls on its suspension (as real AV2 poses do), so its
sensors see the ground from a slightly different attitude every sweep. Object id 0 is the ground, 1..A the agents in
``Scene.agents`` order, A+1.. the static structures (``Scene.static_ids``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deltaflow.geometry import se3_from_rt
from deltaflow.sim.trajectory import Trajectory

GROUND_ID = 0

# Annotated cuboids are the physical shape grown by this much on every side, so a return whose
# range noise pushes it off the surface (|noise| ≤ range_noise_clip_m < pad) is still inside its box.
ANNOTATION_PAD_M = 0.05


@dataclass
class GroundPlane:
    """z = z0 + gx·x + gy·y in the city frame, limited to the world rectangle, plus a centimetre relief.

    The relief (a few world-fixed waves, |relief| ≤ ``relief_max_m``) is what real road surfaces have:
    without it, the ground rings of a spinning LiDAR look the same from every position, which pins
    LiDAR odometry to zero motion. The map raster holds the plane (``height``), as real maps hold a
    smooth surface.
    """

    z0: float
    gx: float
    gy: float
    relief_k: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))     # (M, 2) rad/m wave vectors
    relief_amp: np.ndarray = field(default_factory=lambda: np.zeros(0))        # (M,) metres
    relief_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))      # (M,) rad

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return self.z0 + self.gx * xy[..., 0] + self.gy * xy[..., 1]

    @property
    def relief_max_m(self) -> float:
        return float(np.abs(self.relief_amp).sum())

    def relief(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        out = np.zeros(xy.shape[:-1])
        for k, a, ph in zip(self.relief_k, self.relief_amp, self.relief_phase):
            out += a * np.sin(xy[..., 0] * k[0] + xy[..., 1] * k[1] + ph)
        return out


@dataclass
class StreetFrame:
    """The street's own 2D frame: s along the road, l to the left; ``city_xy = origin + R(heading)·(s, l)``."""

    origin_xy: np.ndarray   # (2,)
    heading: float          # rad, direction of +s in the city frame

    def to_city(self, sl: np.ndarray) -> np.ndarray:
        sl = np.asarray(sl, dtype=np.float64)
        c, s = np.cos(self.heading), np.sin(self.heading)
        return self.origin_xy + np.stack([c * sl[..., 0] - s * sl[..., 1], s * sl[..., 0] + c * sl[..., 1]], -1)

    def to_street(self, xy: np.ndarray) -> np.ndarray:
        d = np.asarray(xy, dtype=np.float64) - self.origin_xy
        c, s = np.cos(self.heading), np.sin(self.heading)
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


@dataclass
class Primitives:
    """Static boxes and cylinders as arrays (one row per primitive), each with an object id."""

    box_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_id: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    cyl_base: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cyl_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_height: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_id: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))


@dataclass
class SurfaceProps:
    """How a surface returns light: reflectivity 0..255, range-noise multiplier, pass-through probability."""

    reflectivity: float
    noise_scale: float = 1.0
    porosity: float = 0.0


@dataclass
class BodyMotion:
    """Pitch and roll of the ego body on its suspension: each a sum of sines (amplitudes in rad, Hz)."""

    pitch_amp: np.ndarray
    pitch_hz: np.ndarray
    pitch_phase: np.ndarray
    roll_amp: np.ndarray
    roll_hz: np.ndarray
    roll_phase: np.ndarray

    def angles(self, t_s: float, speed_mps: float) -> tuple[float, float]:
        """(pitch, roll) at ``t_s``; the road excites the suspension less at low speed, barely when stopped."""
        gain = float(np.clip(speed_mps / FULL_BODY_MOTION_SPEED_MPS, 0.05, 1.0))
        pitch = float(np.sum(self.pitch_amp * np.sin(2 * np.pi * self.pitch_hz * t_s + self.pitch_phase)))
        roll = float(np.sum(self.roll_amp * np.sin(2 * np.pi * self.roll_hz * t_s + self.roll_phase)))
        return gain * pitch, gain * roll


FULL_BODY_MOTION_SPEED_MPS = 6.0


@dataclass
class Agent:
    """An annotated object. Its physical shape sits ``clearance_m`` above the ground under its centre."""

    track_uuid: str
    category: str
    size_lwh: np.ndarray          # physical shape (3,), metres; cylinders have l = w = diameter
    shape: str                    # "box" | "cylinder" | a vehicle of vehicle_shapes.SHAPE_PARTS ("car", "bus", …)
    clearance_m: float
    trajectory: Trajectory
    surface: SurfaceProps

    @property
    def annotation_lwh(self) -> np.ndarray:
        return self.size_lwh + 2.0 * ANNOTATION_PAD_M

    def pose_at(self, ground: GroundPlane, t_s) -> tuple[np.ndarray, np.ndarray]:
        """(centre (..., 3) of the physical shape, yaw (...)) in the city frame at times ``t_s``."""
        xy, yaw = self.trajectory.at(t_s)
        z = ground.height(xy) + self.clearance_m + 0.5 * self.size_lwh[2]
        return np.concatenate([xy, z[..., None]], axis=-1), yaw

    def city_SE3_object(self, ground: GroundPlane, t_s: float) -> np.ndarray:
        centre, yaw = self.pose_at(ground, float(t_s))
        return se3_from_rt(rotation_z(float(yaw)), centre)


@dataclass
class Scene:
    ground: GroundPlane
    street: StreetFrame
    world_s: tuple[float, float]          # street extent along s (the ground exists only inside)
    world_half_width: float               # and |l| ≤ this
    road_half_width: float                # drivable area |l| ≤ this (map vector data)
    lane_centers_l: list[float]
    ego_trajectory: Trajectory
    agents: list[Agent]
    static: Primitives
    static_surface: dict[int, SurfaceProps]   # object id → surface
    ground_surface: SurfaceProps
    city_name: str = "SIM"
    body_motion: BodyMotion | None = None      # None: the ego stays level with the ground
    static_kind: dict[int, str] = field(default_factory=dict)   # object id → "building", "kerb", "sign", …

    @property
    def static_ids(self) -> np.ndarray:
        return np.array(sorted(self.static_surface), dtype=np.int32)

    def agent_id(self, index: int) -> int:
        return index + 1

    def surface_of(self, object_id: int) -> SurfaceProps:
        if object_id == GROUND_ID:
            return self.ground_surface
        if object_id <= len(self.agents):
            return self.agents[object_id - 1].surface
        return self.static_surface[object_id]

    def inside_world(self, xy: np.ndarray) -> np.ndarray:
        sl = self.street.to_street(xy)
        return (sl[..., 0] >= self.world_s[0]) & (sl[..., 0] <= self.world_s[1]) & (
            np.abs(sl[..., 1]) <= self.world_half_width)

    def city_SE3_ego(self, t_s: float) -> np.ndarray:
        """Ego pose: on the ground, its z axis along the ground normal, heading the trajectory's yaw,
        then pitched and rolled by the body motion (AV2's ego frame: x forward, y left, z up)."""
        xy, yaw = self.ego_trajectory.at(float(t_s))
        t = np.array([xy[0], xy[1], float(self.ground.height(xy))])
        up = np.array([-self.ground.gx, -self.ground.gy, 1.0])
        up /= np.linalg.norm(up)
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        forward -= forward.dot(up) * up
        forward /= np.linalg.norm(forward)
        R = np.stack([forward, np.cross(up, forward), up], axis=1)
        if self.body_motion is not None:
            pitch, roll = self.body_motion.angles(float(t_s), self.ego_trajectory.speed_at(float(t_s)))
            R = R @ rotation_y(pitch) @ rotation_x(roll)
        return se3_from_rt(R, t)


def rotation_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
