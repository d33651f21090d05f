"""Write a :class:`SimulatedLog` as a Waymo Open v1.4 segment: one TFRecord of ``Frame`` messages.

    <out>/segment-<log_id>_with_camera_labels.tfrecord   one Frame per sweep (10 Hz)
    <out>/maps/segment-<log_id>_with_camera_labels/ground_height.npy, se2.json
                                                          ZeroFlow-style ground raster (what the reference reads)

Each frame holds the TOP LiDAR's first return as range images (zlib-compressed ``MatrixFloat``, as the
official schema defines them): range/intensity/elongation/no-label-zone, the per-pixel pose and the
scene-flow image (vx, vy, vz, class); the calibration (beam inclinations, extrinsic), the frame pose,
the timestamp and the 3D boxes (``laser_labels``) of the annotated agents.

The simulator's rays are assigned to their range-image pixel; the point a file holds is that pixel's
reconstruction (row inclination, column azimuth, range), so the truth (``truth_log``) is the log with
those points, and its analytic flow is the rigid motion of the object each pixel hit.

Flow labels follow the release's definition (dataset.proto): for a point of frame t inside a box that
also exists at t−1, (vx, vy, vz) = (its position at t − its position at t−1, both in the world) / Δt,
expressed in the vehicle-frame axes at t (ego motion removed), class = the box type; points in no box
get class 0 and zero velocity; box points of the first frame (no previous frame) get class −1.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deltaflow.atomic_write import atomic_path, write_text
from deltaflow.data.waymo import proto
from deltaflow.data.waymo.frame import encode_matrix
from deltaflow.data.waymo.range_image import pixel_columns, pixel_points, pose_to_euler
from deltaflow.data.waymo.tfrecord import write_records
from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.lidar import SweepReturns
from deltaflow.sim.simulated_log import SimulatedLog

# AV2 category of a simulated agent → Waymo label type (Waymo labels four classes; None = not labelled,
# allowed only for agents that never move, whose points are then background with zero velocity).
WAYMO_TYPE_OF_CATEGORY: dict[str, int | None] = {
    **dict.fromkeys(("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB", "SCHOOL_BUS",
                     "ARTICULATED_BUS", "VEHICULAR_TRAILER", "RAILED_VEHICLE", "MESSAGE_BOARD_TRAILER",
                     "TRAFFIC_LIGHT_TRAILER"), proto.TYPE_VEHICLE),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"), proto.TYPE_PEDESTRIAN),
    **dict.fromkeys(("BICYCLIST", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER"), proto.TYPE_CYCLIST),
    **dict.fromkeys(("SIGN", "STOP_SIGN", "MOBILE_PEDESTRIAN_CROSSING_SIGN"), proto.TYPE_SIGN),
    **dict.fromkeys(("BICYCLE", "MOTORCYCLE", "BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "ANIMAL",
                     "DOG"), None),
}
RASTER_CELL_M = 0.3
NO_RETURN = -1.0   # range (and every other channel) of a pixel without a return


def straight_line_agents(scene):
    """The scene with every moving agent on a straight line at its mean speed (for checks: then Waymo's
    backward label, the motion t−1 → t, is also the motion t → t+1 that our labels hold)."""
    from deltaflow.sim import trajectory as tj

    agents = []
    for a in scene.agents:
        tr = a.trajectory
        if not tr.is_static:
            step = tr.xy[-1] - tr.xy[0]
            speed = float(np.linalg.norm(step) / (tr.times_s[-1] - tr.times_s[0]))
            new = tj.integrate(tr.times_s, tr.xy[0], float(np.arctan2(step[1], step[0])),
                               tj.constant(tr.times_s, speed), np.zeros(len(tr.times_s)))
            a = dataclasses.replace(a, trajectory=new)
        agents.append(a)
    return dataclasses.replace(scene, agents=agents)


def segment_name(log_id: str) -> str:
    return f"segment-{log_id}_with_camera_labels"


def waymo_types(log: SimulatedLog) -> np.ndarray:
    """(A,) Waymo type of each agent (0 = not labelled); a moving agent must have a type."""
    out = np.zeros(len(log.scene.agents), dtype=np.int64)
    for k, agent in enumerate(log.scene.agents):
        if agent.category not in WAYMO_TYPE_OF_CATEGORY:
            raise ValueError(f"waymo writer: no Waymo type for simulated category {agent.category}")
        t = WAYMO_TYPE_OF_CATEGORY[agent.category]
        if t is None and not agent.trajectory.is_static:
            raise ValueError(f"waymo writer: agent {k} ({agent.category}) moves but has no Waymo type: "
                             f"its points would get a wrong (static) flow label")
        out[k] = t or 0
    return out


@dataclasses.dataclass
class PixelSweep:
    rows: np.ndarray
    cols: np.ndarray
    ranges: np.ndarray      # float32, what the image holds
    keep: np.ndarray        # (N,) indices of the sweep's returns that are TOP returns


def assign_pixels(log: SimulatedLog, sweep: SweepReturns) -> PixelSweep:
    """Range-image pixel of each return of the first (TOP) unit; every ray gets its own pixel."""
    unit = log.units[0]
    h, w = len(unit.elevations), unit.num_azimuths
    keep = np.nonzero(np.isin(sweep.laser_number, unit.laser_numbers))[0]
    p_sensor = transform_points(inverse_se3(unit.ego_SE3_sensor), sweep.points_ego[keep].astype(np.float64))
    ranges = np.linalg.norm(p_sensor, axis=1).astype(np.float32)
    c = pixel_columns(np.arctan2(p_sensor[:, 1], p_sensor[:, 0]), w, unit.ego_SE3_sensor)
    # the sweep's azimuths are the columns' shifted by one common phase: remove it, then round
    frac = np.angle(np.mean(np.exp(2j * np.pi * c))) / (2 * np.pi)
    cols = np.mod(np.round(c - frac), w).astype(np.int64)
    grid_row = np.searchsorted(np.sort(unit.laser_numbers), sweep.laser_number[keep])
    rank = np.argsort(unit.laser_numbers)[grid_row]            # grid row (ascending elevation) of each laser
    rows = (h - 1 - rank).astype(np.int64)
    flat = rows * w + cols
    if len(np.unique(flat)) != len(flat):
        raise ValueError("waymo writer: two returns fell on one range-image pixel (the unit's azimuth step must be "
                         "360° / columns)")
    return PixelSweep(rows, cols, ranges, keep)


def truth_log(log: SimulatedLog) -> tuple[SimulatedLog, list[PixelSweep]]:
    """The log as the Waymo files hold it: TOP returns only, each at its pixel's reconstructed point,
    in range-image order (row-major, as a reader lists the pixels)."""
    unit = log.units[0]
    sweeps, pixels = [], []
    for sweep in log.sweeps:
        px = assign_pixels(log, sweep)
        order = np.lexsort((px.cols, px.rows))
        px = PixelSweep(px.rows[order], px.cols[order], px.ranges[order], px.keep[order])
        pts = pixel_points(px.rows, px.cols, px.ranges, unit.elevations, unit.num_azimuths, unit.ego_SE3_sensor)
        k = px.keep
        sweeps.append(SweepReturns(pts.astype(np.float32), sweep.intensity[k], sweep.laser_number[k],
                                   sweep.offset_ns[k], sweep.object_id[k]))
        pixels.append(px)
    return dataclasses.replace(log, units=[unit], sweeps=sweeps), pixels


def backward_velocity(log: SimulatedLog, i: int, types: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(velocity (N, 3) m/s in the vehicle-frame axes at i, class (N,)) of the truth log's sweep i."""
    sweep = log.sweeps[i]
    n_agents = len(log.scene.agents)
    p = sweep.points_ego.astype(np.float64)
    vel = np.zeros((len(p), 3))
    cls = np.zeros(len(p), dtype=np.int64)
    agent = (sweep.object_id >= 1) & (sweep.object_id <= n_agents)
    g = log.scene.ground
    for k in np.unique(sweep.object_id[agent]):
        m = sweep.object_id == k
        t = types[k - 1]
        if t == 0:
            continue                                   # unlabelled and static: background, zero velocity
        if i == 0:
            cls[m] = -1                                # no previous frame: no flow label
            continue
        a = log.scene.agents[k - 1]
        dt = (log.timestamps_ns[i] - log.timestamps_ns[i - 1]) * 1e-9
        M = a.city_SE3_object(g, log.time_s(i - 1)) @ inverse_se3(a.city_SE3_object(g, log.time_s(i)))
        pw = transform_points(log.city_SE3_ego[i], p[m])
        d_world = pw - transform_points(M, pw)
        vel[m] = d_world @ log.city_SE3_ego[i][:3, :3] / dt      # world → vehicle axes at i
        cls[m] = t
    return vel, cls


@dataclasses.dataclass
class FrameData:
    """What one frame holds, in the units of both layouts (v1 Frame message, v2 Parquet rows)."""

    context_name: str
    timestamp_us: int
    pose: np.ndarray              # (4, 4) world_SE3_vehicle
    image: np.ndarray             # (H, W, 4) range, intensity, elongation, no-label zone
    pose_image: np.ndarray        # (H, W, 6) roll, pitch, yaw, x, y, z
    flow: np.ndarray              # (H, W, 4) vx, vy, vz, class
    labels: list[dict]            # id, type, center (3,), lwh (3,), heading, speed (3,), num_top_points


def frame_data(log: SimulatedLog, px: PixelSweep, i: int, types: np.ndarray) -> FrameData:
    """The truth log's sweep i as range images and boxes."""
    unit = log.units[0]
    h, w = len(unit.elevations), unit.num_azimuths
    sweep = log.sweeps[i]
    r, c = px.rows, px.cols
    image = np.full((h, w, 4), NO_RETURN, dtype=np.float32)
    image[r, c, 0] = px.ranges
    image[r, c, 1] = sweep.intensity.astype(np.float32) / 255.0
    image[r, c, 2] = 0.0                                     # elongation: none simulated
    image[r, c, 3] = NO_RETURN                               # no no-label zones
    pose_img = np.zeros((h, w, 6), dtype=np.float32)
    pose_img[:] = pose_to_euler(log.city_SE3_ego[i])         # the ego does not move during a simulated sweep
    vel, cls = backward_velocity(log, i, types)
    flow = np.zeros((h, w, 4), dtype=np.float32)
    flow[..., 3] = -1.0
    flow[r, c, :3] = vel
    flow[r, c, 3] = cls
    poses, lwh = log.agent_boxes(i)
    counts = np.bincount(sweep.object_id, minlength=len(types) + 1)
    g = log.scene.ground
    t = log.time_s(i)
    labels = []
    for k, agent in enumerate(log.scene.agents):
        if types[k] == 0:
            continue
        T = poses[k]
        v_world = (agent.pose_at(g, t + 0.005)[0] - agent.pose_at(g, t - 0.005)[0]) / 0.01
        labels.append({"id": agent.track_uuid, "type": int(types[k]), "center": T[:3, 3].copy(), "lwh": lwh[k].copy(),
                       "heading": float(np.arctan2(T[1, 0], T[0, 0])),
                       "speed": log.city_SE3_ego[i][:3, :3].T @ v_world, "num_top_points": int(counts[k + 1])})
    return FrameData(log.log_id, int(log.timestamps_ns[i] // 1000), log.city_SE3_ego[i], image, pose_img, flow, labels)


def frame_bytes(log: SimulatedLog, px: PixelSweep, i: int, types: np.ndarray) -> bytes:
    """One serialized v1 Frame of the truth log's sweep i."""
    unit = log.units[0]
    d = frame_data(log, px, i, types)
    frame = proto.Frame()
    frame.context.name = d.context_name
    c = frame.context.laser_calibrations.add()
    c.name = proto.LASER_TOP
    c.beam_inclinations.extend(unit.elevations.tolist())
    c.beam_inclination_min = float(unit.elevations.min())
    c.beam_inclination_max = float(unit.elevations.max())
    c.extrinsic.transform.extend(unit.ego_SE3_sensor.reshape(-1).tolist())
    frame.timestamp_micros = d.timestamp_us
    frame.pose.transform.extend(d.pose.reshape(-1).tolist())
    frame.map_pose_offset.x = frame.map_pose_offset.y = frame.map_pose_offset.z = 0.0
    laser = frame.lasers.add()
    laser.name = proto.LASER_TOP
    laser.ri_return1.range_image_compressed = encode_matrix(d.image)
    laser.ri_return1.range_image_pose_compressed = encode_matrix(d.pose_image)
    laser.ri_return1.range_image_flow_compressed = encode_matrix(d.flow)
    for b in d.labels:
        lab = frame.laser_labels.add()
        lab.id, lab.type = b["id"], b["type"]
        lab.box.center_x, lab.box.center_y, lab.box.center_z = (float(v) for v in b["center"])
        lab.box.length, lab.box.width, lab.box.height = (float(v) for v in b["lwh"])
        lab.box.heading = b["heading"]
        lab.metadata.speed_x, lab.metadata.speed_y, lab.metadata.speed_z = (float(x) for x in b["speed"])
        lab.num_lidar_points_in_box = lab.num_top_lidar_points_in_box = b["num_top_points"]
    return frame.SerializeToString()


def write_ground_raster(map_dir: Path, log: SimulatedLog) -> None:
    """ZeroFlow-layout raster: ``ground_height.npy`` (rows = y) and ``se2.json`` {R, t, s}; cell (row, col) =
    round(s · (R·xy + t)), its value the ground plane at the cell centre."""
    scene = log.scene
    sl = np.array([[scene.world_s[0], -scene.world_half_width], [scene.world_s[0], scene.world_half_width],
                   [scene.world_s[1], -scene.world_half_width], [scene.world_s[1], scene.world_half_width]])
    corners = scene.street.to_city(sl)
    lo, hi = np.floor(corners.min(axis=0)) - 5.0, np.ceil(corners.max(axis=0)) + 5.0
    s = 1.0 / RASTER_CELL_M
    w, h = (int(np.ceil((hi - lo)[k] * s)) + 1 for k in range(2))
    xs, ys = lo[0] + np.arange(w) / s, lo[1] + np.arange(h) / s
    heights = scene.ground.height(np.stack(np.meshgrid(xs, ys), axis=-1)).astype(np.float32)
    map_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(map_dir / "ground_height.npy") as tmp, open(tmp, "wb") as fh:
        np.save(fh, heights)
    write_text(map_dir / "se2.json", json.dumps({"R": [[1.0, 0.0], [0.0, 1.0]], "t": [float(-lo[0]), float(-lo[1])],
                                                 "s": s}))


def write_segment(out_dir: Path, log: SimulatedLog, progress: bool = False) -> Path:
    """``segment-<id>_with_camera_labels.tfrecord`` and its ground raster; returns the record path."""
    truth, pixels = truth_log(log)
    types = waymo_types(truth)
    name = segment_name(log.log_id)
    write_ground_raster(Path(out_dir) / "maps" / name, truth)
    frames = (frame_bytes(truth, px, i, types) for i, px in
              enumerate(tqdm(pixels, desc="write", unit="frame", disable=not progress, leave=False)))
    return write_records(Path(out_dir) / f"{name}.tfrecord", frames)


def simulate_waymo_dataset(out_dir: str | Path, num_logs: int, num_frames: int, seed: int = 0,
                           preset: str = "waymo", progress: bool = True, layout: str = "v1") -> list[Path]:
    """``num_logs`` simulated segments as ``out_dir/segment-<id>_with_camera_labels.tfrecord`` (+ maps/),
    or with ``layout="v2"`` as the v2 Parquet components ``out_dir/<tag>/<id>.parquet`` (+ maps/).

    Log k is the same log as ``simulate_dataset``'s log k for the same seed and preset. Resumable: a
    segment file appears only once complete and segments already present are kept; ``out_dir/
    simulation.json`` records the arguments (resuming with others is an error)."""
    from deltaflow.sim.presets import get_preset
    from deltaflow.sim.simulate import MANIFEST_NAME, log_rng, simulate_log
    from deltaflow.sim.streets import make_uuid

    if num_logs < 1 or num_frames < 2:
        raise ValueError(f"need ≥ 1 log of ≥ 2 frames, got {num_logs} × {num_frames}")
    config = get_preset(preset)
    if config.lidar.motion_distortion:
        raise ValueError("waymo format: motion distortion is not simulated for it (per-pixel poses are the frame pose)")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir}: output path exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    if layout not in ("v1", "v2"):
        raise ValueError(f"waymo layout must be v1 or v2, got {layout!r}")
    manifest = {"format": "waymo-open-v1.4-tfrecord" if layout == "v1" else "waymo-open-v2-parquet",
                "generator": "deltaflow.sim", "seed": int(seed),
                "num_frames": int(num_frames), "frame_interval_ns": 100_000_000, "preset": preset,
                "config": config.model_dump(mode="json"), "logs": {}}
    manifest_path = out_dir / MANIFEST_NAME
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        for key in ("format", "seed", "num_frames", "config"):
            if old.get(key) != manifest[key]:
                raise ValueError(f"{manifest_path}: holds logs simulated with a different {key} "
                                 f"({old.get(key)!r}); use another OUT_DIR or the same arguments")
        manifest["logs"] = old.get("logs", {})
    paths = []
    for k in tqdm(range(num_logs), desc="simulate", unit="log", disable=not progress):
        log_id = make_uuid(np.random.default_rng(np.random.SeedSequence([int(seed), k])))
        path = out_dir / (f"{segment_name(log_id)}.tfrecord" if layout == "v1" else f"lidar/{log_id}.parquet")
        if not (path.is_file() and manifest["logs"].get(log_id) == k):
            log = simulate_log(config, num_frames, log_rng(seed, k))
            (write_segment if layout == "v1" else write_segment_v2)(out_dir, log, progress=progress)
            manifest["logs"][log_id] = k
            write_text(manifest_path, json.dumps(manifest, indent=2))
        paths.append(path)
    return paths


def write_segment_v2(out_dir: Path, log: SimulatedLog, progress: bool = False) -> Path:
    """The log in the v2 layout: ``out_dir/<tag>/<log_id>.parquet`` per component (official column names
    and types, :mod:`deltaflow.data.waymo.v2`; the flow table in ``lidar_flow/``), the ground raster in
    ``out_dir/maps/<log_id>/``. The lidar table is written last: a segment is listed once it exists."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from deltaflow.data.waymo import v2

    truth, pixels = truth_log(log)
    types = waymo_types(truth)
    unit = truth.units[0]
    out_dir = Path(out_dir)
    write_ground_raster(out_dir / "maps" / log.log_id, truth)
    cols: dict[str, dict[str, list]] = {c: {f.name: [] for f in v2.schema(c)} for c in v2.TAGS}
    for i, px in enumerate(tqdm(pixels, desc="write", unit="frame", disable=not progress, leave=False)):
        d = frame_data(truth, px, i, types)
        for comp, img in ((v2.LIDAR, d.image), (v2.POSE, d.pose_image), (v2.FLOW, d.flow)):
            c = cols[comp]
            c[v2.K_SEG].append(d.context_name)
            c[v2.K_TS].append(d.timestamp_us)
            c[v2.K_LASER].append(proto.LASER_TOP)
            values, shape = v2.image_columns(comp)
            c[values].append(img.reshape(-1))
            c[shape].append(list(img.shape))
        c = cols[v2.VEHICLE]
        c[v2.K_SEG].append(d.context_name)
        c[v2.K_TS].append(d.timestamp_us)
        c[f"[{v2.VEHICLE}].world_from_vehicle.transform"].append(d.pose.reshape(-1).tolist())
        c, b = cols[v2.BOX], f"[{v2.BOX}]"
        for lab in d.labels:
            c[v2.K_SEG].append(d.context_name)
            c[v2.K_TS].append(d.timestamp_us)
            c[v2.K_OBJ].append(lab["id"])
            for k, a in enumerate("xyz"):
                c[f"{b}.box.center.{a}"].append(float(lab["center"][k]))
                c[f"{b}.box.size.{a}"].append(float(lab["lwh"][k]))
                c[f"{b}.speed.{a}"].append(float(lab["speed"][k]))
            c[f"{b}.box.heading"].append(lab["heading"])
            c[f"{b}.type"].append(lab["type"])
            c[f"{b}.num_lidar_points_in_box"].append(lab["num_top_points"])
            c[f"{b}.num_top_lidar_points_in_box"].append(lab["num_top_points"])
    c = cols[v2.CALIB]
    c[v2.K_SEG].append(log.log_id)
    c[v2.K_LASER].append(proto.LASER_TOP)
    c[f"[{v2.CALIB}].extrinsic.transform"].append(unit.ego_SE3_sensor.reshape(-1).tolist())
    c[f"[{v2.CALIB}].beam_inclination.min"].append(float(unit.elevations.min()))
    c[f"[{v2.CALIB}].beam_inclination.max"].append(float(unit.elevations.max()))
    c[f"[{v2.CALIB}].beam_inclination.values"].append(unit.elevations.tolist())
    for comp in [c for c in v2.TAGS if c != v2.LIDAR] + [v2.LIDAR]:
        sch = v2.schema(comp)
        table = pa.Table.from_pydict({f.name: pa.array(cols[comp][f.name], f.type) for f in sch}, schema=sch)
        path = out_dir / v2.TAGS[comp] / f"{log.log_id}.parquet"
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
    return out_dir / v2.TAGS[v2.LIDAR] / f"{log.log_id}.parquet"
