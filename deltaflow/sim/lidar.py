"""Rotating multi-beam LiDAR: beam grid, vectorised ray casting with occlusion, noise, dropout, intensity.

Each unit fires a regular grid of rays (beams sorted by elevation × azimuth columns) in its own
frame. Every primitive of the scene is culled to the sub-block of the grid its bounding sphere can
reach and tested against that block at once; the nearest hit per ray wins (occlusion). The Python
loop runs over objects (a few hundred), never over rays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from deltaflow.geometry import inverse_se3, se3_from_rt, transform_points
from deltaflow.sim.config import LidarConfig, LidarUnitConfig
from deltaflow.sim.raycast import ray_plane, ray_vertical_cylinder, ray_yaw_box
from deltaflow.sim.scene import GROUND_ID, Scene
from deltaflow.sim.vehicle_shapes import SHAPE_PARTS, vehicle_parts

TWO_PI = 2.0 * np.pi
_SWEEP_START_AZIMUTH = np.pi   # the spin starts facing backwards and turns clockwise (seen from above)


@dataclass
class LidarUnit:
    name: str
    ego_SE3_sensor: np.ndarray     # (4, 4)
    elevations: np.ndarray         # (B,) rad, ascending (grid rows)
    laser_numbers: np.ndarray      # (B,) uint8 of each grid row
    azimuth_step: float            # rad
    num_azimuths: int

    @classmethod
    def from_config(cls, cfg: LidarUnitConfig) -> "LidarUnit":
        elev = np.deg2rad(np.asarray(cfg.elevations_deg, dtype=np.float64))
        order = np.argsort(elev, kind="stable")
        n_az = int(round(360.0 / cfg.azimuth_step_deg))
        R = Rotation.from_euler("xyz", cfg.rpy_deg, degrees=True).as_matrix()
        return cls(
            name=cfg.name,
            ego_SE3_sensor=se3_from_rt(R, np.asarray(cfg.translation_m)),
            elevations=elev[order],
            laser_numbers=(cfg.first_laser_number + order).astype(np.uint8),
            azimuth_step=TWO_PI / n_az,
            num_azimuths=n_az,
        )

    def directions(self, phase: float) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (B, n_az, 3) in the sensor frame and the column azimuths (n_az,)."""
        az = phase + np.arange(self.num_azimuths) * self.azimuth_step
        ce, se = np.cos(self.elevations)[:, None], np.sin(self.elevations)[:, None]
        dirs = np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), se), axis=-1)
        return dirs, az


@dataclass
class SweepReturns:
    """Returns of all units for one sweep; points in the ego frame at the sweep time."""

    points_ego: np.ndarray      # (N, 3) float64
    intensity: np.ndarray       # (N,) uint8
    laser_number: np.ndarray    # (N,) uint8
    offset_ns: np.ndarray       # (N,) int32, firing time after the sweep timestamp (0 without distortion)
    object_id: np.ndarray       # (N,) int32: 0 ground, 1..A agents, A+1.. static structures


class _HitBuffer:
    """Nearest hit so far for every ray of one unit's grid."""

    def __init__(self, shape: tuple[int, int]):
        self.t = np.full(shape, np.inf)
        self.obj = np.full(shape, -1, dtype=np.int32)
        self.cos = np.zeros(shape)

    def update(self, rows: slice, cols: slice, t: np.ndarray, cos: np.ndarray, obj: int) -> None:
        tb = self.t[rows, cols]
        t = t.reshape(tb.shape)
        closer = t < tb
        if closer.any():
            tb[closer] = t[closer]
            self.obj[rows, cols][closer] = obj
            self.cos[rows, cols][closer] = cos.reshape(tb.shape)[closer]


def _azimuth_slices(unit: LidarUnit, phase: float, lo: float, hi: float) -> list[slice]:
    """Column slices whose azimuth lies in [lo, hi] (mod 2π), with one column of margin."""
    n = unit.num_azimuths
    j_lo = int(np.floor((lo - phase) / unit.azimuth_step)) - 1
    j_hi = int(np.ceil((hi - phase) / unit.azimuth_step)) + 1
    if j_hi - j_lo + 1 >= n:
        return [slice(0, n)]
    start = j_lo % n
    stop = start + (j_hi - j_lo + 1)
    if stop <= n:
        return [slice(start, stop)]
    return [slice(start, n), slice(0, stop - n)]


def _grid_block(unit, phase, center_sensor, radius, upright=None):
    """Rows slice and column slices of the grid that can see a sphere (centre in the sensor frame).

    ``upright`` = (half height, horizontal radius, city up in the sensor frame) of an upright object
    inside that sphere: it narrows the rows to the elevations its z range can take, which for low or
    tall objects near the sensor (kerbs, poles) is a small part of what the sphere allows.
    """
    x, y, z = center_sensor
    r_xy = np.hypot(x, y)
    dist = np.hypot(r_xy, z)
    if dist <= radius * 1.0001:
        return slice(0, len(unit.elevations)), [slice(0, unit.num_azimuths)]
    alpha = np.arcsin(radius / dist)
    elev = np.arctan2(z, r_xy)
    lo, hi = elev - alpha, elev + alpha
    if upright is not None:
        half_h, rad_xy, up = upright
        uz = abs(float(up[2]))
        tilt = np.sqrt(max(0.0, 1.0 - uz * uz))
        z_half = uz * half_h + tilt * rad_xy                 # the object's extent along the sensor's z…
        d_half = tilt * half_h + rad_xy                      # …and across it
        d_min, d_max = r_xy - d_half, r_xy + d_half
        if d_min > 1e-6:
            z_lo, z_hi = z - z_half, z + z_half
            lo = max(lo, np.arctan2(z_lo, d_min if z_lo < 0 else d_max))
            hi = min(hi, np.arctan2(z_hi, d_min if z_hi > 0 else d_max))
    rows = slice(int(np.searchsorted(unit.elevations, lo - 1e-6, "left")),
                 int(np.searchsorted(unit.elevations, hi + 1e-6, "right")))
    if abs(elev) + alpha >= 0.5 * np.pi - 1e-6:
        return rows, [slice(0, unit.num_azimuths)]
    half = np.arcsin(min(1.0, np.sin(alpha) / np.cos(elev)))
    az = np.arctan2(y, x) % TWO_PI
    return rows, _azimuth_slices(unit, phase, az - half, az + half)


def fire_offsets_s(azimuths: np.ndarray, rotation_hz: float) -> np.ndarray:
    """Time after the sweep start at which each azimuth column fires (clockwise spin)."""
    return ((_SWEEP_START_AZIMUTH - azimuths) % TWO_PI) / TWO_PI / rotation_hz


def cast_sweep(scene: Scene, cfg: LidarConfig, units: list[LidarUnit], t_s: float,
               rng: np.random.Generator) -> SweepReturns:
    """Ray-cast one sweep at time ``t_s`` (seconds since the first sweep) for every unit."""
    city_SE3_ego = scene.city_SE3_ego(t_s)
    ego_SE3_city = inverse_se3(city_SE3_ego)
    outs = []
    for unit in units:
        outs.append(_cast_unit(scene, cfg, unit, city_SE3_ego, ego_SE3_city, t_s, rng))
    return SweepReturns(*(np.concatenate([o[k] for o in outs]) for k in range(5)))


def _cast_unit(scene, cfg, unit, city_SE3_ego, ego_SE3_city, t_s, rng):
    city_SE3_sensor = city_SE3_ego @ unit.ego_SE3_sensor
    R, origin = city_SE3_sensor[:3, :3], city_SE3_sensor[:3, 3]
    phase = rng.uniform(0.0, unit.azimuth_step)          # sweeps sample different azimuths
    dirs_sensor, az = unit.directions(phase)
    dirs = dirs_sensor @ R.T                             # (B, n_az, 3) city frame
    shape = dirs.shape[:2]
    col_offset_s = fire_offsets_s(az, cfg.rotation_hz) if cfg.motion_distortion else np.zeros(len(az))
    hits = _HitBuffer(shape)
    all_rows, all_cols = slice(0, shape[0]), slice(0, shape[1])

    # Ground plane, only inside the world rectangle.
    g = scene.ground
    norm = np.linalg.norm([-g.gx, -g.gy, 1.0])
    flat = dirs.reshape(-1, 3)
    t, cos = ray_plane(origin, flat, np.array([-g.gx, -g.gy, 1.0]) / norm, g.z0 / norm)
    finite = np.isfinite(t)
    inside = np.zeros_like(finite)
    inside[finite] = scene.inside_world(origin[:2] + flat[finite, :2] * t[finite, None])
    hits.update(all_rows, all_cols, np.where(inside, t, np.inf), cos, GROUND_ID)

    sensor_SE3_city = inverse_se3(city_SE3_sensor)
    up_sensor = sensor_SE3_city[:3, 2]                       # city +z in the sensor frame

    def cast(obj_id, center, radius, fn, porosity, upright=None, c_s=None):
        if c_s is None:
            c_s = transform_points(sensor_SE3_city, np.asarray(center, dtype=np.float64)[None])[0]
        nearest = float(np.linalg.norm(c_s)) - radius
        if nearest > cfg.max_range_m:
            return
        rows, col_slices = _grid_block(unit, phase, c_s, radius, None if upright is None else (*upright, up_sensor))
        if rows.stop <= rows.start:
            return
        for cols in col_slices:
            if not (hits.t[rows, cols] > nearest).any():     # hidden behind what was hit already
                continue
            block = dirs[rows, cols].reshape(-1, 3)
            t, cos = fn(block, rows, cols)
            if porosity > 0.0:
                t = np.where(rng.random(len(t)) < porosity, np.inf, t)
            hits.update(rows, cols, t, cos, obj_id)

    # Static primitives nearest first, so that a block whose rays all hit something nearer already
    # (the ground, a facade in front) is skipped; their centres go to the sensor frame at once.
    st = scene.static
    box_r = np.linalg.norm(st.box_half, axis=1)
    box_cs = transform_points(sensor_SE3_city, st.box_center)
    cyl_c = st.cyl_base.copy()
    cyl_c[:, 2] += 0.5 * st.cyl_height
    cyl_r = np.hypot(st.cyl_radius, 0.5 * st.cyl_height)
    cyl_cs = transform_points(sensor_SE3_city, cyl_c)
    nearest = np.concatenate([np.linalg.norm(box_cs, axis=1) - box_r, np.linalg.norm(cyl_cs, axis=1) - cyl_r])
    n_box = len(box_r)
    for j in np.argsort(nearest, kind="stable"):
        if nearest[j] > cfg.max_range_m:
            break
        if j < n_box:
            obj = int(st.box_id[j])
            c, yaw, half = st.box_center[j], st.box_yaw[j], st.box_half[j]
            cast(obj, c, float(box_r[j]),
                 lambda d, r, cl, c=c, yaw=yaw, half=half: ray_yaw_box(origin, d, c, yaw, half),
                 scene.static_surface[obj].porosity, upright=(float(half[2]), float(np.hypot(half[0], half[1]))),
                 c_s=box_cs[j])
        else:
            k = j - n_box
            obj = int(st.cyl_id[k])
            base, rad, h = st.cyl_base[k], float(st.cyl_radius[k]), float(st.cyl_height[k])
            cast(obj, cyl_c[k], float(cyl_r[k]),
                 lambda d, r, cl, base=base, rad=rad, h=h: ray_vertical_cylinder(origin, d, base, rad, h),
                 scene.static_surface[obj].porosity, upright=(0.5 * h, rad), c_s=cyl_cs[k])

    sweep_len_s = 1.0 / cfg.rotation_hz
    for i, agent in enumerate(scene.agents):
        moving = cfg.motion_distortion and agent.trajectory.max_speed() > 0.0
        center, yaw = agent.pose_at(scene.ground, t_s + (0.5 * sweep_len_s if moving else 0.0))
        half = 0.5 * agent.size_lwh
        radius = float(np.linalg.norm(half))
        radius_xy = float(np.hypot(half[0], half[1]))
        if moving:
            radius += agent.trajectory.max_speed() * sweep_len_s
            radius_xy += agent.trajectory.max_speed() * sweep_len_s
        parts = vehicle_parts(agent.shape, agent.size_lwh) if agent.shape in SHAPE_PARTS else None

        def fn(d, rows, cols, agent=agent, center=center, yaw=yaw, half=half, moving=moving, parts=parts):
            if moving:   # per-ray pose at each column's firing time
                c_t, yaw_t = agent.pose_at(scene.ground, t_s + col_offset_s[cols])
                n_rows = rows.stop - rows.start
                c_ray = np.broadcast_to(c_t[None], (n_rows,) + c_t.shape).reshape(-1, 3)
                yaw_ray = np.broadcast_to(yaw_t[None], (n_rows, len(yaw_t))).reshape(-1)
            else:
                c_ray, yaw_ray = center, float(yaw)
            if agent.shape == "cylinder":
                base = c_ray - np.array([0.0, 0.0, half[2]])
                return ray_vertical_cylinder(origin, d, base, float(half[0]), float(agent.size_lwh[2]))
            if parts is not None:
                return _ray_parts(origin, d, c_ray, yaw_ray, parts)
            return ray_yaw_box(origin, d, c_ray, yaw_ray, half)

        cast(scene.agent_id(i), center, radius, fn, agent.surface.porosity, upright=(float(half[2]), radius_xy))

    if len(g.relief_amp):
        _apply_relief(g, origin, flat, hits)

    # Returns: range window, dropout, range noise, intensity.
    t_hit = hits.t
    valid = np.isfinite(t_hit) & (t_hit >= cfg.min_range_m) & (t_hit <= cfg.max_range_m)
    rows, cols = np.nonzero(valid)
    keep = rng.random(len(rows)) >= cfg.dropout
    rows, cols = rows[keep], cols[keep]
    obj = hits.obj[rows, cols]
    noise_scale, refl = _surface_tables(scene)
    scale = noise_scale[obj]
    noise = np.clip(rng.normal(0.0, cfg.range_noise_m, len(rows)), -cfg.range_noise_clip_m,
                    cfg.range_noise_clip_m) * scale
    rng_m = t_hit[rows, cols] + noise
    points_city = origin + dirs[rows, cols] * rng_m[:, None]
    points_ego = transform_points(ego_SE3_city, points_city)
    cos = hits.cos[rows, cols]
    inten = refl[obj] * (0.35 + 0.65 * cos) + rng.normal(0.0, cfg.intensity_noise, len(rows))
    intensity = np.clip(np.round(inten), 0, 255).astype(np.uint8)
    offset_ns = np.round(col_offset_s[cols] * 1e9).astype(np.int32)
    return points_ego, intensity, unit.laser_numbers[rows], offset_ns, obj.astype(np.int32)


def _apply_relief(g, origin, flat, hits) -> None:
    """Move the ground hits onto the relief (after occlusion was decided on the plane: a few cm).

    Newton steps Δt = −r / (d_z − ∇g·d_xy) on the height residual r = z − plane − relief (d_z < 0
    downwards, so a bump comes nearer), from the plane hit; grazing rays move at most ±0.5 m.
    """
    f = np.flatnonzero(hits.obj.reshape(-1) == GROUND_ID)
    d = flat[f]
    t_plane = hits.t.reshape(-1)[f]
    slope_dot = np.minimum(d[:, 2] - (g.gx * d[:, 0] + g.gy * d[:, 1]), -1e-3)
    t_f = t_plane.copy()
    for _ in range(3):
        p = origin + d * t_f[:, None]
        r = p[:, 2] - g.height(p[:, :2]) - g.relief(p[:, :2])
        t_f = np.clip(t_f - r / slope_dot, t_plane - 0.5, t_plane + 0.5)
    hits.t.reshape(-1)[f] = t_f


def _ray_parts(origin, dirs, center, yaw, parts):
    """Nearest hit on a vehicle's parts (yaw boxes of one rigid object, offsets in its frame)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
    left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=-1)
    best_t, best_cos = None, None
    for offset, half in parts:
        c = center + offset[0] * heading + offset[1] * left + np.array([0.0, 0.0, offset[2]])
        t, cos = ray_yaw_box(origin, dirs, c, yaw, half)
        if best_t is None:
            best_t, best_cos = t, cos
        else:
            nearer = t < best_t
            best_t, best_cos = np.where(nearer, t, best_t), np.where(nearer, cos, best_cos)
    return best_t, best_cos


def _surface_tables(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Noise multiplier and reflectivity indexed by object id."""
    n = 1 + len(scene.agents) + len(scene.static_surface)
    ids = scene.static_ids
    if len(ids) and (ids[0] != len(scene.agents) + 1 or ids[-1] != n - 1):
        raise ValueError("static object ids must follow the agent ids contiguously")
    noise = np.ones(n)
    refl = np.zeros(n)
    for obj in range(n):
        s = scene.surface_of(obj)
        noise[obj], refl[obj] = s.noise_scale, s.reflectivity
    return noise, refl
