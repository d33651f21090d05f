"""Write a :class:`SimulatedLog` in the raw Argoverse 2 sensor-log layout.

    <log_dir>/sensors/lidar/<timestamp_ns>.feather     x, y, z float32 (ego frame), intensity u8,
                                                       laser_number u8, offset_ns i32
    <log_dir>/city_SE3_egovehicle.feather              timestamp_ns, qw qx qy qz, tx_m ty_m tz_m
    <log_dir>/calibration/egovehicle_SE3_sensor.feather sensor_name + pose (up_lidar, down_lidar, …)
    <log_dir>/calibration/intrinsics.feather           camera intrinsics: no cameras, so zero rows
    <log_dir>/annotations.feather                      cuboids in the ego frame of each sweep
    <log_dir>/map/<log_id>_ground_height_surface____<CITY>.npy   float16 raster, 0.3 m cells
    <log_dir>/map/<log_id>___img_Sim2_city.json        city → raster Sim(2)
    <log_dir>/map/log_map_archive_<log_id>____<CITY>_city_<n>.json   lanes, drivable area, crossings

Column names and dtypes follow the real logs (the sample under ../shared), except x, y, z, which
are float32 here (float16 in the public files) so the ground truth survives the round trip.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
from scipy.spatial.transform import Rotation

from deltaflow.atomic_write import atomic_path, write_text
from deltaflow.sim.lidar import SweepReturns
from deltaflow.sim.scene import Scene
from deltaflow.sim.simulated_log import SimulatedLog

RASTER_CELL_M = 0.3


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternions (..., 4) with qw ≥ 0 (AV2 convention)."""
    q = Rotation.from_matrix(R).as_quat()          # scalar last
    q = np.concatenate([q[..., 3:], q[..., :3]], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


def _write_table(path: Path, columns: dict[str, pa.Array]) -> None:
    with atomic_path(path) as tmp:
        feather.write_feather(pa.table(columns), tmp, compression="lz4")


def _pose_columns(T: np.ndarray) -> dict[str, pa.Array]:
    q = _quat_wxyz(T[..., :3, :3])
    cols = {name: pa.array(q[..., j].reshape(-1), pa.float64()) for j, name in enumerate(("qw", "qx", "qy", "qz"))}
    for j, name in enumerate(("tx_m", "ty_m", "tz_m")):
        cols[name] = pa.array(T[..., j, 3].reshape(-1), pa.float64())
    return cols


def write_sweep(log_dir: Path, timestamp_ns: int, sweep: SweepReturns) -> Path:
    """``sensors/lidar/<timestamp_ns>.feather`` (written as soon as a sweep is cast)."""
    p = sweep.points_ego.astype(np.float32)
    path = Path(log_dir) / "sensors" / "lidar" / f"{int(timestamp_ns)}.feather"
    _write_table(path, {
        "x": pa.array(p[:, 0]), "y": pa.array(p[:, 1]), "z": pa.array(p[:, 2]),
        "intensity": pa.array(sweep.intensity.astype(np.uint8)),
        "laser_number": pa.array(sweep.laser_number.astype(np.uint8)),
        "offset_ns": pa.array(sweep.offset_ns.astype(np.int32)),
    })
    return path


def write_log(log_dir: Path, log: SimulatedLog, sweeps: bool = True) -> Path:
    """Every file of the log; ``sweeps=False`` skips the lidar files (already written by ``write_sweep``)."""
    log_dir = Path(log_dir)
    if sweeps:
        for ts, sweep in zip(log.timestamps_ns, log.sweeps):
            write_sweep(log_dir, int(ts), sweep)
    _write_table(log_dir / "city_SE3_egovehicle.feather",
                 {"timestamp_ns": pa.array(log.timestamps_ns.astype(np.int64)), **_pose_columns(log.city_SE3_ego)})
    _write_table(log_dir / "calibration" / "egovehicle_SE3_sensor.feather",
                 {"sensor_name": pa.array([u.name for u in log.units], pa.string()),
                  **_pose_columns(np.stack([u.ego_SE3_sensor for u in log.units]))})
    _write_table(log_dir / "calibration" / "intrinsics.feather", {
        "sensor_name": pa.array([], pa.string()),
        **{k: pa.array([], pa.float64()) for k in ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3")},
        "height_px": pa.array([], pa.uint16()), "width_px": pa.array([], pa.uint16()),
    })
    _write_annotations(log_dir / "annotations.feather", log)
    write_map(log_dir / "map", log.log_id, log.scene, log.city_SE3_ego)
    return log_dir


def _write_annotations(path: Path, log: SimulatedLog) -> None:
    agents = log.scene.agents
    rows_T, rows_lwh, ts, counts = [], [], [], []
    for i, t in enumerate(log.timestamps_ns):
        poses, lwh = log.agent_boxes(i)
        rows_T.append(poses)
        rows_lwh.append(lwh)
        counts.append(log.num_interior_points(i))
        ts.append(np.full(len(agents), int(t), dtype=np.int64))
    T = np.concatenate(rows_T) if agents else np.zeros((0, 4, 4))
    lwh = np.concatenate(rows_lwh) if agents else np.zeros((0, 3))
    n_frames = len(log.timestamps_ns)
    cols = {
        "timestamp_ns": pa.array(np.concatenate(ts) if agents else np.zeros(0, np.int64)),
        "track_uuid": pa.array([a.track_uuid for a in agents] * n_frames, pa.string()),
        "category": pa.array([a.category for a in agents] * n_frames, pa.string()),
        "length_m": pa.array(lwh[:, 0], pa.float64()),
        "width_m": pa.array(lwh[:, 1], pa.float64()),
        "height_m": pa.array(lwh[:, 2], pa.float64()),
    }
    pose = _pose_columns(T)
    for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"):
        cols[k] = pose[k]
    cols["num_interior_pts"] = pa.array(np.concatenate(counts) if agents else np.zeros(0, np.int64), pa.int64())
    _write_table(path, cols)


def write_map(map_dir: Path, log_id: str, scene: Scene, city_SE3_ego: np.ndarray) -> None:
    """Ground-height raster (the exact plane, sampled at cell centres), its Sim(2), the vector map."""
    map_dir.mkdir(parents=True, exist_ok=True)
    city = scene.city_name
    corners = scene.street.to_city(np.array([[scene.world_s[0], -scene.world_half_width],
                                             [scene.world_s[0], scene.world_half_width],
                                             [scene.world_s[1], -scene.world_half_width],
                                             [scene.world_s[1], scene.world_half_width]]))
    lo = np.floor(corners.min(axis=0)) - 5.0
    hi = np.ceil(corners.max(axis=0)) + 5.0
    s = 1.0 / RASTER_CELL_M
    w, h = (int(np.ceil((hi - lo)[k] * s)) for k in range(2))
    # av2 indexes cell (row=y, col=x) = floor(s·(p + t)); the value is the plane at the cell centre.
    xs = lo[0] + (np.arange(w) + 0.5) / s
    ys = lo[1] + (np.arange(h) + 0.5) / s
    heights = scene.ground.z0 + scene.ground.gx * xs[None, :] + scene.ground.gy * ys[:, None]
    _save_atomic_npy(map_dir / f"{log_id}_ground_height_surface____{city}.npy", heights.astype(np.float16))
    write_text(map_dir / f"{log_id}___img_Sim2_city.json",
                       json.dumps({"R": [1.0, 0.0, 0.0, 1.0], "t": [float(-lo[0]), float(-lo[1])], "s": s}))
    write_text(map_dir / f"log_map_archive_{log_id}____{city}_city_{_map_number(log_id)}.json",
                       json.dumps(vector_map(scene)))


def _map_number(log_id: str) -> int:
    return int(log_id.replace("-", "")[:8], 16) % 100_000


def vector_map(scene: Scene) -> dict:
    """Minimal AV2 vector map: one straight lane segment per lane, the road as drivable area, crossings."""
    def pt(s, l):
        xy = scene.street.to_city(np.array([s, l]))
        return {"x": round(float(xy[0]), 3), "y": round(float(xy[1]), 3),
                "z": round(float(scene.ground.height(xy)), 3)}

    s0, s1 = scene.world_s
    lanes = {}
    half_lane = 1.75
    for k, l_c in enumerate(scene.lane_centers_l):
        forward = l_c < 0                       # right-hand traffic: l < 0 drives towards +s
        a, b = (s0, s1) if forward else (s1, s0)
        left, right = (l_c + half_lane, l_c - half_lane) if forward else (l_c - half_lane, l_c + half_lane)
        lane_id = 1000 + k
        neighbours = [1000 + j for j, other in enumerate(scene.lane_centers_l)
                      if (other < 0) == forward and abs(other - l_c) == 2 * half_lane]
        lanes[str(lane_id)] = {
            "id": lane_id, "is_intersection": False, "lane_type": "VEHICLE",
            "left_lane_boundary": [pt(a, left), pt(b, left)],
            "right_lane_boundary": [pt(a, right), pt(b, right)],
            "left_lane_mark_type": "DOUBLE_SOLID_YELLOW" if abs(left) < 1e-6 else "DASHED_WHITE",
            "right_lane_mark_type": "SOLID_WHITE" if abs(abs(right) - 2 * 2 * half_lane) < 1e-6 else "DASHED_WHITE",
            "successors": [], "predecessors": [],
            "right_neighbor_id": next((n for n in neighbours if abs(scene.lane_centers_l[n - 1000]) > abs(l_c)), None),
            "left_neighbor_id": next((n for n in neighbours if abs(scene.lane_centers_l[n - 1000]) < abs(l_c)), None),
        }
    r = scene.road_half_width
    drivable = {"2000": {"id": 2000, "area_boundary": [pt(s0, -r), pt(s1, -r), pt(s1, r), pt(s0, r)]}}
    s_mid = 0.5 * (s0 + s1)
    crossings = {"3000": {"id": 3000, "edge1": [pt(s_mid - 2.0, -r), pt(s_mid - 2.0, r)],
                          "edge2": [pt(s_mid + 2.0, -r), pt(s_mid + 2.0, r)]}}
    return {"pedestrian_crossings": crossings, "lane_segments": lanes, "drivable_areas": drivable}


def _save_atomic_npy(path: Path, arr: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, arr)
