"""Procedural street scenes: the street's layout, its traffic and pedestrians (static content: structures.py).

Layout in the street frame (s along the road, l to the left, right-hand traffic):
four 3.5 m lanes (|l| ≤ 7), parking strips (7 ≤ |l| ≤ 9.4), kerbs, sidewalks (9.4 ≤ |l| ≤ 13.4), then
the frontage and buildings; cross streets at intersections carry cross traffic. Each seed draws a
density (sparse suburb to dense downtown) that scales traffic, pedestrians and street furniture. Agents are placed by rejection sampling so that, at every frame and
half-frame, each footprint stays ``CLEARANCE_M`` away from every other agent, the ego and every
static footprint (kerbs: ``structures.KERB_GAP_M``): the official loader grows boxes by 0.2 m
(±0.1 m), so no box ever swallows a return of another object, and the GT flow it derives is exactly
the rigid motion of what was hit.
"""
from __future__ import annotations

import uuid
from dataclasses import dataclass

import numpy as np

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.sim import trajectory as tj
from deltaflow.sim.config import FRAME_INTERVAL_NS, SceneConfig
from deltaflow.sim.scene import Agent, BodyMotion, GroundPlane, Primitives, Scene, StreetFrame, SurfaceProps
from deltaflow.sim.structures import CROSS_STREET_HALF_M, KERB_GAP_M, KERB_L, build_structures

CLEARANCE_M = 0.5                 # minimum gap between footprints (agents, ego, static structures)
LANE_WIDTH_M = 3.5
LANE_CENTERS_L = (-5.25, -1.75, 1.75, 5.25)   # l < 0 drives towards +s
ROAD_HALF_WIDTH_M = 9.4                        # lanes + parking strips: the drivable area
SIDEWALK_L = (9.4, 13.4)
EGO_SIZE_LWH = np.array([4.9, 2.0, 1.6])


@dataclass(frozen=True)
class CategorySpec:
    lwh_min: tuple[float, float, float]
    lwh_max: tuple[float, float, float]
    speed: tuple[float, float]
    shape: str
    clearance_m: float
    reflectivity: tuple[float, float]


CATEGORIES: dict[str, CategorySpec] = {
    "REGULAR_VEHICLE": CategorySpec((4.2, 1.8, 1.4), (5.0, 2.0, 1.8), (5.0, 14.0), "car", 0.25, (20, 120)),
    "LARGE_VEHICLE": CategorySpec((5.5, 2.1, 2.2), (7.0, 2.4, 2.8), (5.0, 12.0), "car", 0.30, (20, 100)),
    "BUS": CategorySpec((11.0, 2.5, 3.0), (12.5, 2.6, 3.3), (5.0, 11.0), "bus", 0.30, (30, 110)),
    "BOX_TRUCK": CategorySpec((6.5, 2.3, 3.0), (8.5, 2.5, 3.5), (5.0, 12.0), "box_truck", 0.30, (40, 120)),
    "PEDESTRIAN": CategorySpec((0.5, 0.5, 1.55), (0.6, 0.6, 1.9), (0.8, 1.8), "cylinder", 0.15, (10, 45)),
    "BICYCLIST": CategorySpec((1.7, 0.6, 1.6), (1.9, 0.7, 1.8), (3.0, 7.0), "box", 0.15, (15, 60)),
    "MOTORCYCLIST": CategorySpec((2.0, 0.8, 1.5), (2.3, 0.9, 1.7), (6.0, 14.0), "box", 0.15, (20, 90)),
    "WHEELED_DEVICE": CategorySpec((1.0, 0.5, 1.0), (1.2, 0.6, 1.2), (1.5, 4.0), "box", 0.15, (20, 70)),
    "BICYCLE": CategorySpec((1.6, 0.5, 0.9), (1.9, 0.7, 1.2), (0.0, 0.0), "box", 0.12, (20, 90)),
    "BOLLARD": CategorySpec((0.22, 0.22, 0.8), (0.3, 0.3, 1.0), (0.0, 0.0), "cylinder", 0.12, (60, 140)),
    "CONSTRUCTION_CONE": CategorySpec((0.3, 0.3, 0.6), (0.4, 0.4, 0.8), (0.0, 0.0), "cylinder", 0.12, (120, 220)),
}
VEHICLE_MIX = {"REGULAR_VEHICLE": 0.7, "LARGE_VEHICLE": 0.1, "BOX_TRUCK": 0.1, "BUS": 0.1}
PARKED_MIX = {"REGULAR_VEHICLE": 0.75, "LARGE_VEHICLE": 0.17, "BOX_TRUCK": 0.08}
assert all(c in CATEGORY_TO_INDEX for c in CATEGORIES)


def make_uuid(rng: np.random.Generator) -> str:
    """A version-4 UUID string drawn from ``rng`` (deterministic by seed)."""
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


# --- footprints and collision checks ---------------------------------------------------------------

def _overlap(cA, yA, hA, cB, yB, hB) -> np.ndarray:
    """Separating-axis test for oriented rectangles (broadcasting); True where they overlap."""
    axes_A = np.stack([np.stack([np.cos(yA), np.sin(yA)], -1), np.stack([-np.sin(yA), np.cos(yA)], -1)], -2)
    axes_B = np.stack([np.stack([np.cos(yB), np.sin(yB)], -1), np.stack([-np.sin(yB), np.cos(yB)], -1)], -2)
    d = cB - cA
    overlap = np.ones(np.broadcast_shapes(d.shape[:-1]), dtype=bool)
    for axes in (axes_A, axes_B):
        for k in range(2):
            u = axes[..., k, :]
            rA = hA[..., 0] * np.abs((u * axes_A[..., 0, :]).sum(-1)) + hA[..., 1] * np.abs((u * axes_A[..., 1, :]).sum(-1))
            rB = hB[..., 0] * np.abs((u * axes_B[..., 0, :]).sum(-1)) + hB[..., 1] * np.abs((u * axes_B[..., 1, :]).sum(-1))
            overlap &= np.abs((u * d).sum(-1)) <= rA + rB
    return overlap


class _Occupancy:
    """Accepted footprints (static ones fixed, moving ones sampled at the check times)."""

    def __init__(self, check_times: np.ndarray):
        self.times = check_times
        self.static_c = np.zeros((0, 2))
        self.static_yaw = np.zeros(0)
        self.static_half = np.zeros((0, 2))
        self.moving: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add_static(self, center_xy, yaw, half_lw) -> None:
        self.static_c = np.vstack([self.static_c, np.reshape(center_xy, (1, 2))])
        self.static_yaw = np.append(self.static_yaw, yaw)
        self.static_half = np.vstack([self.static_half, np.reshape(half_lw, (1, 2))])

    def add_track(self, traj: tj.Trajectory, half_lw) -> None:
        xy, yaw = traj.at(self.times)
        self.moving.append((xy, yaw, np.asarray(half_lw, dtype=np.float64)))

    def is_free(self, traj: tj.Trajectory, half_lw) -> bool:
        xy, yaw = traj.at(self.times)                       # (T, 2), (T,)
        h = np.asarray(half_lw, dtype=np.float64) + 0.5 * CLEARANCE_M
        r = np.linalg.norm(h)
        # Bounding circles first; the exact rectangle test only where the circles meet.
        if len(self.static_yaw):
            hs = self.static_half + 0.5 * CLEARANCE_M
            d = np.linalg.norm(xy[:, None] - self.static_c[None], axis=-1)          # (T, S)
            ti, si = np.nonzero(d <= r + np.linalg.norm(hs, axis=1)[None])
            if len(ti) and _overlap(xy[ti], yaw[ti], h, self.static_c[si], self.static_yaw[si], hs[si]).any():
                return False
        for oxy, oyaw, oh in self.moving:
            ho = oh + 0.5 * CLEARANCE_M
            ti = np.flatnonzero(np.linalg.norm(xy - oxy, axis=1) <= r + np.linalg.norm(ho))
            if len(ti) and _overlap(xy[ti], yaw[ti], h, oxy[ti], oyaw[ti], ho).any():
                return False
        return True


# --- the scene -------------------------------------------------------------------------------------

class _Builder:
    def __init__(self, cfg: SceneConfig, num_frames: int, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.duration_s = (num_frames - 1) * FRAME_INTERVAL_NS * 1e-9
        self.times = tj.clock(self.duration_s)
        half_frame = 0.5 * FRAME_INTERVAL_NS * 1e-9
        self.occupancy = _Occupancy(np.arange(0.0, self.duration_s + 0.11, half_frame))
        self.boxes: list[tuple] = []       # (centre, yaw, half, surface, kind)
        self.cyls: list[tuple] = []        # (base, radius, height, surface, kind)
        self.agents: list[Agent] = []
        self.density = float(rng.uniform(*cfg.density_range))          # sparse suburb … dense downtown
        self.building_density = min(1.0, cfg.building_density * (0.75 + 0.25 * self.density))
        self.world_half_width = cfg.world_half_width_m
        self.clearance_m = CLEARANCE_M

    def uniform(self, lo_hi) -> float:
        return float(self.rng.uniform(*lo_hi))

    def build(self) -> Scene:
        cfg, rng = self.cfg, self.rng
        street = StreetFrame(origin_xy=rng.uniform(-100.0, 100.0, 2), heading=float(rng.uniform(0, 2 * np.pi)))
        slope = self.uniform((0.0, cfg.max_slope))
        slope_dir = rng.uniform(0, 2 * np.pi)
        self.ground = GroundPlane(z0=self.uniform((-1.0, 1.0)), gx=slope * np.cos(slope_dir), gy=slope * np.sin(slope_dir),
                                  **self._relief())
        self.street = street

        ego = self._ego_trajectory()
        ego_s_end = float(street.to_street(ego.xy[-1])[0])
        self.s_range = (-cfg.road_margin_m, max(ego_s_end, 0.0) + cfg.road_margin_m)
        self.occupancy.add_track(ego, EGO_SIZE_LWH[:2] / 2)
        self._layout(ego)

        build_structures(self)
        self._traffic()

        static_surface: dict[int, SurfaceProps] = {}
        prims = Primitives()
        first = len(self.agents) + 1
        rows_b = [(first + i, *b) for i, b in enumerate(self.boxes)]   # (id, …, surface, kind)
        rows_c = [(first + len(self.boxes) + i, *c) for i, c in enumerate(self.cyls)]
        if rows_b:
            prims.box_id = np.array([r[0] for r in rows_b], np.int32)
            prims.box_center = np.array([r[1] for r in rows_b])
            prims.box_yaw = np.array([r[2] for r in rows_b])
            prims.box_half = np.array([r[3] for r in rows_b])
        if rows_c:
            prims.cyl_id = np.array([r[0] for r in rows_c], np.int32)
            prims.cyl_base = np.array([r[1] for r in rows_c])
            prims.cyl_radius = np.array([r[2] for r in rows_c])
            prims.cyl_height = np.array([r[3] for r in rows_c])
        static_kind: dict[int, str] = {}
        for r in rows_b + rows_c:
            static_surface[r[0]] = r[4]
            static_kind[r[0]] = r[5]
        return Scene(
            ground=self.ground, street=street, world_s=self.s_range, world_half_width=cfg.world_half_width_m,
            road_half_width=ROAD_HALF_WIDTH_M, lane_centers_l=list(LANE_CENTERS_L), ego_trajectory=ego,
            agents=self.agents, static=prims, static_surface=static_surface,
            ground_surface=SurfaceProps(reflectivity=self.uniform((12.0, 25.0))), city_name=cfg.city_name,
            body_motion=self._body_motion(), static_kind=static_kind,
        )

    def _relief(self) -> dict:
        """Centimetre waves of the road surface (wavelengths 0.8–8 m), summing to ≤ ``ground_relief_m``."""
        n = 6
        if self.cfg.ground_relief_m <= 0.0:
            return {}
        wavelength = np.exp(self.rng.uniform(np.log(0.8), np.log(8.0), n))
        angle = self.rng.uniform(0.0, np.pi, n)
        k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
        amp = self.rng.uniform(0.5, 1.0, n)
        amp *= self.cfg.ground_relief_m / amp.sum()
        return {"relief_k": k, "relief_amp": amp, "relief_phase": self.rng.uniform(0.0, 2 * np.pi, n)}

    def _body_motion(self) -> BodyMotion | None:
        lo, hi = self.cfg.body_motion_deg
        if hi <= 0.0:
            return None
        def part():   # a slow and a faster mode, the faster one half as strong
            amp = np.radians(self.uniform((lo, hi))) * np.array([1.0, 0.5])
            return amp, self.rng.uniform([0.3, 1.0], [1.0, 2.5]), self.rng.uniform(0.0, 2 * np.pi, 2)
        (pa, pf, pp), (ra, rf, rp) = part(), part()
        return BodyMotion(pa, pf, pp, ra, rf, rp)

    def _layout(self, ego: tj.Trajectory) -> None:
        """Cross streets and crosswalks, drawn before anything is placed."""
        cfg, rng = self.cfg, self.rng
        s0, s1 = self.s_range
        ego_s = self.street.to_street(ego.xy)[:, 0]
        self.intersections: list[float] = []
        s = s0 + self.uniform((20.0, cfg.intersection_spacing_m[1]))
        while s < s1 - 20.0:
            if rng.random() < cfg.intersection_prob:
                self.intersections.append(float(s))
            s += self.uniform(cfg.intersection_spacing_m)
        # Crosswalks at every intersection, and one mid-block near the ego's path.
        self.crosswalks = [x + k * (CROSS_STREET_HALF_M - 2.0) for x in self.intersections for k in (-1.0, 1.0)]
        mid = self.uniform((float(ego_s.min()) - 10.0, float(ego_s.max()) + 30.0))
        if all(abs(mid - x) > CROSS_STREET_HALF_M + 4.0 for x in self.intersections):
            self.crosswalks.append(mid)

    def spacing(self, lo_hi) -> tuple[float, float]:
        """A spacing range scaled by the scene's density (denser: closer)."""
        return (lo_hi[0] / self.density, lo_hi[1] / self.density)

    def count(self, n: int) -> int:
        return int(round(n * self.density))

    # -- helpers in the street frame
    def _traj(self, s0, l0, heading_street, speed, yaw_rate=None) -> tj.Trajectory:
        xy0 = self.street.to_city(np.array([s0, l0]))
        yaw0 = self.street.heading + heading_street
        if yaw_rate is None:
            yaw_rate = np.zeros(len(self.times))
        return tj.integrate(self.times, xy0, yaw0, speed, yaw_rate)

    def _ego_trajectory(self) -> tj.Trajectory:
        v = self.uniform(self.cfg.ego_speed_mps)
        if self.rng.random() < self.cfg.ego_stop_prob:
            speed = tj.stop_and_go(self.times, v, self.uniform((0.0, max(self.duration_s * 0.6, 0.1))),
                                   self.uniform((1.5, 3.0)), self.uniform((0.5, 3.0)), self.uniform((1.0, 2.0)))
        else:
            speed = tj.constant(self.times, v)
        l0 = float(self.rng.choice([-1.75, -5.25]))
        return self._traj(0.0, l0, 0.0, speed)

    def add_box(self, s, l, ds, dl, z_bottom, height, surface, kind: str, yaw_street=0.0, footprint=True,
                footprint_half_l: float | None = None):
        """A static box; ``footprint_half_l`` registers a narrower footprint (kerbs: a smaller gap suffices)."""
        xy = self.street.to_city(np.array([s, l]))
        yaw = self.street.heading + yaw_street
        self.boxes.append((np.array([xy[0], xy[1], z_bottom + 0.5 * height]), yaw,
                           np.array([0.5 * ds, 0.5 * dl, 0.5 * height]), surface, kind))
        if footprint:
            self.occupancy.add_static(xy, yaw, [0.5 * ds, 0.5 * dl if footprint_half_l is None else footprint_half_l])

    def add_cyl(self, s, l, radius, z_bottom, height, surface, kind: str, footprint=True):
        xy = self.street.to_city(np.array([s, l]))
        self.cyls.append((np.array([xy[0], xy[1], z_bottom]), radius, height, surface, kind))
        if footprint:
            self.occupancy.add_static(xy, 0.0, [radius, radius])

    def ground_z(self, s, l, spread=0.0) -> float:
        """Ground height at (s, l) minus the largest drop within ``spread`` m, minus 0.3 m (structures reach into the ground)."""
        slope = np.hypot(self.ground.gx, self.ground.gy)
        return float(self.ground.height(self.street.to_city(np.array([s, l])))) - slope * spread - 0.3

    # -- agents
    def _try_add(self, category: str, make_traj) -> bool:
        spec = CATEGORIES[category]
        for _ in range(self.cfg.placement_tries):
            lwh = self.rng.uniform(spec.lwh_min, spec.lwh_max)
            if spec.shape == "cylinder":
                lwh[1] = lwh[0]
            traj = make_traj(lwh)
            if self.occupancy.is_free(traj, lwh[:2] / 2):
                self.occupancy.add_track(traj, lwh[:2] / 2)
                self.agents.append(Agent(
                    track_uuid=make_uuid(self.rng), category=category, size_lwh=lwh, shape=spec.shape,
                    clearance_m=spec.clearance_m, trajectory=traj,
                    surface=SurfaceProps(self.uniform(spec.reflectivity))))
                return True
        return False

    def _lane_traj(self, category, lanes):
        """A vehicle-like agent in a lane: constant speed, stop-and-go or a lane change."""
        spec = CATEGORIES[category]

        def make(lwh):
            l0 = float(self.rng.choice(lanes))
            heading = 0.0 if l0 < 0 else np.pi
            v = self.uniform(spec.speed)
            s0 = self.uniform(self.s_range)
            kind = self.rng.random()
            yaw_rate = None
            if kind < 0.2:
                speed = tj.stop_and_go(self.times, v, self.uniform((0.0, self.duration_s + 0.1)),
                                       self.uniform((2.0, 4.0)), self.uniform((0.5, 4.0)), self.uniform((1.0, 2.5)))
            else:
                speed = tj.constant(self.times, v)
                if kind > 0.8 and abs(abs(l0) - 3.5) < 2.0 and category != "BICYCLIST":
                    # Both lanes of a direction: inner → outer is to the driver's right (−), outer → inner left (+).
                    lateral = LANE_WIDTH_M if abs(l0) > 3.5 else -LANE_WIDTH_M
                    yaw_rate = tj.lane_change_yaw_rate(self.times, v, lateral, self.uniform((0.0, self.duration_s)),
                                                       self.uniform((3.0, 5.0)))
            return self._traj(s0, l0, heading, speed, yaw_rate)
        return make

    def _traffic(self) -> None:
        cfg, rng = self.cfg, self.rng
        cats, probs = list(VEHICLE_MIX), np.array(list(VEHICLE_MIX.values()))
        for _ in range(self.count(cfg.num_moving_vehicles)):
            c = str(rng.choice(cats, p=probs / probs.sum()))
            self._try_add(c, self._lane_traj(c, LANE_CENTERS_L))
        for x in self.intersections:
            for _ in range(cfg.num_cross_vehicles):
                c = str(rng.choice(cats, p=probs / probs.sum()))
                self._try_add(c, self._cross_traj(c, x))
        for _ in range(self.count(cfg.num_motorcyclists)):
            self._try_add("MOTORCYCLIST", self._lane_traj("MOTORCYCLIST", LANE_CENTERS_L))
        for _ in range(self.count(cfg.num_bicyclists)):
            self._try_add("BICYCLIST", self._lane_traj("BICYCLIST", (-6.3, 6.3)))
        pcats, pprobs = list(PARKED_MIX), np.array(list(PARKED_MIX.values()))
        for _ in range(self.count(cfg.num_parked_vehicles)):
            c = str(rng.choice(pcats, p=pprobs / pprobs.sum()))
            self._try_add(c, self._parked_at_kerb)
        for _ in range(self.count(cfg.num_static_objects)):
            c = str(rng.choice(["BOLLARD", "CONSTRUCTION_CONE", "BICYCLE"]))
            self._try_add(c, lambda lwh, c=c: self._parked(self.uniform((10.3, 10.8)) if c != "BICYCLE"
                                                           else self.uniform((12.4, 12.9))))
        for _ in range(self.count(cfg.num_pedestrians)):
            self._try_add("PEDESTRIAN", self._sidewalk_traj("PEDESTRIAN"))
        for _ in range(self.count(cfg.num_wheeled_devices)):
            self._try_add("WHEELED_DEVICE", self._sidewalk_traj("WHEELED_DEVICE"))
        for _ in range(cfg.num_crossing_pedestrians):
            self._try_add("PEDESTRIAN", self._crossing_traj)

    def _cross_traj(self, category, x):
        """Cross traffic on the cross street at ``x``: through the intersection along l."""
        spec = CATEGORIES[category]

        def make(lwh):
            lane = float(self.rng.choice(LANE_CENTERS_L))        # lane offset along s
            direction = 1.0 if lane < 0 else -1.0                # right-hand traffic on the cross street
            l0 = -direction * self.uniform((15.0, self.cfg.world_half_width_m + 10.0))
            v = self.uniform(spec.speed)
            return self._traj(x - direction * lane, l0, direction * 0.5 * np.pi, tj.constant(self.times, v))
        return make

    def _parked_at_kerb(self, lwh):
        """Parked against the kerb: its edge ``KERB_GAP_M`` + 0.01 m from the kerb stone."""
        return self._parked(KERB_L[0] - KERB_GAP_M - 0.5 * float(lwh[1]) - 0.01)

    def _parked(self, abs_l):
        side = float(self.rng.choice([-1.0, 1.0]))
        heading = 0.0 if side < 0 else np.pi
        return self._traj(self.uniform(self.s_range), side * abs_l, heading, tj.constant(self.times, 0.0))

    def _sidewalk_traj(self, category):
        spec = CATEGORIES[category]

        def make(lwh):
            side = float(self.rng.choice([-1.0, 1.0]))
            l0 = side * self.uniform((SIDEWALK_L[0] + 0.9, SIDEWALK_L[1] - 0.9))
            heading = float(self.rng.choice([0.0, np.pi]))
            v = self.uniform(spec.speed)
            kind = self.rng.random()
            if kind < 0.15:
                speed = tj.constant(self.times, 0.0)          # standing
            elif kind < 0.35:
                speed = tj.stop_and_go(self.times, v, self.uniform((0.0, self.duration_s + 0.1)), 1.5,
                                       self.uniform((1.0, 5.0)), 1.0)
            else:
                speed = tj.constant(self.times, v)
            return self._traj(self.uniform(self.s_range), l0, heading, speed)
        return make

    def _crossing_traj(self, lwh):
        """Wait on one sidewalk, cross the street at constant speed, stop on the other side."""
        side = float(self.rng.choice([-1.0, 1.0]))
        v = self.uniform(CATEGORIES["PEDESTRIAN"].speed)
        start = self.uniform((0.0, max(self.duration_s * 0.7, 0.1)))
        width = 2 * (SIDEWALK_L[0] + 0.6)
        accel = 1.5
        speed = tj.window(self.times, v, start, start + width / v + v / accel, accel)   # covers ≈ width
        heading = -0.5 * np.pi if side > 0 else 0.5 * np.pi
        s0 = float(self.rng.choice(self.crosswalks)) + self.uniform((-1.2, 1.2))   # on a crosswalk (kerb open)
        return self._traj(s0, side * (SIDEWALK_L[0] + 0.6), heading, speed)


def generate_street_scene(cfg: SceneConfig, num_frames: int, rng: np.random.Generator) -> Scene:
    """A random street for a log of ``num_frames`` sweeps (deterministic given ``rng``)."""
    if num_frames < 1:
        raise ValueError(f"num_frames must be ≥ 1, got {num_frames}")
    return _Builder(cfg, num_frames, rng).build()
