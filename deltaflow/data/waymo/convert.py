"""One Waymo segment (a v1.4 scene-flow TFRecord) → one HDF5 log in our schema (docs/waymo.md).

Per frame t: TOP first-return points in the vehicle frame, pose, ground mask; with a next frame t+1
in the same segment also the labels of the pair (t, t+1):

* Waymo's (vx, vy, vz) of a point of frame t is its world-frame displacement from t−1 to t over the
  frame interval, in the vehicle axes at t (ego motion removed; dataset.proto, "Scalable Scene Flow").
  Our label is the total flow of a point of frame t to t+1 in metres per frame (vehicle frame at t+1
  minus vehicle frame at t), so Waymo's label of frame t describes the wrong interval. Default
  (``flow_from="next_frame"``): frame t+1's labels give, for each of its points p', where it was at t
  (world w' − R₁·v'·Δt); the rigid fit of those pairs per box is the box's motion M from t to t+1, and
  a point p of frame t in that box moves to  pose₁⁻¹·M·pose₀·p  — exact for rigid boxes, whatever the
  acceleration (boxes with fewer than 3 labelled points at t+1 take the rotation from the boxes' yaw
  change). Points in no box (class 0) get the ego flow T·p − p (T = pose₁⁻¹·pose₀); points of a box
  with no labelled point at t+1 are not valid (its motion is unknown, like an AV2 cuboid without a
  successor); box points of frame t without a label of their own (class −1: a box first seen at t,
  e.g. every box of the first frame) get their box's motion and are valid.
  ``flow_from="velocity"``: (T·p − p) + R_T·v·Δt with frame t's own v (constant velocity, exact only
  for agents without acceleration or rotation); ``"reference"``: (T·p − p) + v/10 (the reference's).
  With those two, class −1 is not valid. No-label-zone points are never valid.
* categories: a box point takes its box's Waymo type, mapped by ``WAYMO_CLASS_TO_AV2``;
  ``flow_instance_id`` is the box that holds the point (of its class; nearest within
  ``instance_margin_m``), 1-based in order of first appearance of its track id (0 = none).
* ground: a ZeroFlow-layout raster ``<maps>/<segment>/ground_height.npy`` + ``se2.json`` where there
  is one (the reference's rule: |z − h| ≤ 0.4 m or z < h, world frame + map_pose_offset), else linefit.
* The shared steps (checks, ground fit, the poses check, the file) are :mod:`deltaflow.data.ingest.writer`'s.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Iterator, Literal

import numpy as np

import deltaflow
from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.config import StrictModel
from deltaflow.data import schema
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ground.raster import HeightRaster
from deltaflow.data.ingest.attrs import LogAttrs
from deltaflow.data.ingest.frames import Frame, LogPlan
from deltaflow.data.ingest.writer import LogResult, write_log
from deltaflow.data.point_index import PointGrid
from deltaflow.data.waymo.frame import WaymoFrame, decode_frame
from deltaflow.data.waymo.range_image import apply_rigid
from deltaflow.data.waymo.tfrecord import WaymoDataError, read_records
from deltaflow.geometry import inverse_se3, relative_pose

logger = logging.getLogger(__name__)

NOMINAL_FRAME_RATE_HZ = 10.0
# Waymo flow class → AV2 category (the reference's table; -1 and 0 are background).
WAYMO_CLASS_TO_AV2: dict[int, str] = {-1: "NONE", 0: "NONE", 1: "REGULAR_VEHICLE", 2: "PEDESTRIAN", 3: "SIGN",
                                      4: "BICYCLIST"}
_CLASS_LUT = np.array([CATEGORY_TO_INDEX[WAYMO_CLASS_TO_AV2[c]] for c in range(-1, 5)], dtype=np.uint8)


class WaymoOptions(StrictModel):
    """How labels are computed; recorded in each file's ``gt_options`` attribute."""

    ground: Literal["auto", "map", "linefit", "ransac", "none"] = "auto"   # auto: map raster if any, else linefit
    ground_threshold_m: float = 0.4          # the reference's map rule (ZeroFlow rasters)
    # next_frame: box motion t → t+1 fitted to frame t+1's labels (exact); velocity: frame t's own labels
    # extrapolated (constant velocity); reference: the reference's ego flow + v/10.
    flow_from: Literal["next_frame", "velocity", "reference"] = "next_frame"
    instance_margin_m: float = 0.5


def waymo_category(flow_class: np.ndarray) -> np.ndarray:
    return _CLASS_LUT[flow_class.astype(np.int64) + 1]


def _box_distance(points: np.ndarray, box) -> np.ndarray:
    """Distance (m) from points (vehicle frame) to a yaw box, 0 inside."""
    c, s = np.cos(box.heading), np.sin(box.heading)
    d = points - box.center
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    out = np.maximum(np.abs(local) - 0.5 * box.lwh, 0.0)
    return np.linalg.norm(out, axis=1)


def point_boxes(frame: WaymoFrame, margin_m: float) -> np.ndarray:
    """(N,) index into ``frame.boxes`` of each point's box (−1 = none): the nearest box within ``margin_m``
    of the point's class (1..4), or of any class for a point without a flow label (class −1).

    Each box measures only the points of a cube around it that holds every point within ``margin_m``
    of it (``PointGrid``): the others are farther, so the result is that of measuring every point.
    Kept on the frame: each frame is f1 of one pair and f0 of the next."""
    cached = frame.point_boxes.get(margin_m)
    if cached is not None:
        return cached
    out = np.full(len(frame.points), -1, dtype=np.int64)
    best = np.full(len(frame.points), np.inf)
    grid = PointGrid(frame.points) if frame.boxes else None
    of_class: dict[int, np.ndarray] = {}
    for j, box in enumerate(frame.boxes):
        if box.label_type not in of_class:
            of_class[box.label_type] = (frame.flow_class == box.label_type) | (frame.flow_class == -1)
        half = 0.5 * np.asarray(box.lwh, dtype=np.float64)
        reach = max(float(np.hypot(half[0], half[1])), float(half[2])) + margin_m + 0.01
        idx = grid.near(np.asarray(box.center, dtype=np.float64), reach)
        idx = idx[of_class[box.label_type][idx]]
        if not len(idx):
            continue
        dist = _box_distance(frame.points[idx], box)
        take = (dist <= margin_m) & (dist < best[idx])
        best[idx[take]] = dist[take]
        out[idx[take]] = j
    frame.point_boxes[margin_m] = out
    return out


def members_by_box(box_of: np.ndarray, num_boxes: int) -> list[np.ndarray]:
    """For each box j, the ascending indices i with ``box_of[i] == j`` (−1: no box): one sort, not a pass
    over every point per box."""
    inside = np.flatnonzero(box_of >= 0)
    order = inside[np.argsort(box_of[inside], kind="stable")]
    bounds = np.searchsorted(box_of[order], np.arange(num_boxes + 1))
    return [order[bounds[j]:bounds[j + 1]] for j in range(num_boxes)]


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """4×4 rigid M with M·a ≈ b (least squares), or None when the points do not fix a rotation."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    A, B = a - ca, b - cb
    if len(a) < 3 or np.linalg.svd(A, compute_uv=False)[1] < 0.02 * np.sqrt(len(a)):  # (near-)collinear
        return None
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    M = np.eye(4)
    M[:3, :3] = Vt.T @ D @ U.T
    M[:3, 3] = cb - M[:3, :3] @ ca
    return M


def _world_heading(pose: np.ndarray, heading: float) -> float:
    return float(np.arctan2(pose[1, 0], pose[0, 0]) + heading)


def box_motions(f0: WaymoFrame, f1: WaymoFrame, boxes1: np.ndarray, dt_s: float) -> dict[str, tuple[np.ndarray, bool]]:
    """World-frame rigid motion t → t+1 of each box of frame t+1 from its points' labels, by track id.

    A point p' of frame t+1 with velocity v' was at w' − R₁·v'·Δt at t (world w' = pose₁·p'), so the
    box's motion is the rigid fit of those pairs: (M, True), exact for rigid labels. With fewer than 3
    labelled points, or collinear ones, the fit fixes no full rotation: then M is a yaw about the world z
    axis (fitted to the points' xy where they spread, else the yaw change of the two frames'
    ``laser_labels`` boxes) and the translation that fits the points on average: (M, False).
    """
    out = {}
    rows = np.flatnonzero((f1.flow_class >= 1) & (boxes1 >= 0))     # the labelled points of boxes: all it uses
    world = apply_rigid(f1.pose, f1.points[rows])
    R1 = np.eye(4)
    R1[:3, :3] = f1.pose[:3, :3]
    prev = world - apply_rigid(R1, f1.velocity[rows].astype(np.float64) * dt_s)
    heading0 = {b.track_id: _world_heading(f0.pose, b.heading) for b in f0.boxes}
    for box, m in zip(f1.boxes, members_by_box(boxes1[rows], len(f1.boxes))):
        if not len(m):
            continue
        M = _kabsch(prev[m], world[m])
        exact = M is not None
        if M is None:
            a, b = prev[m], world[m]
            A, B = a[:, :2] - a[:, :2].mean(axis=0), b[:, :2] - b[:, :2].mean(axis=0)
            if len(a) >= 2 and np.abs(A).max() > 0.05:    # points spread in xy: the yaw about world z from them
                dyaw = float(np.arctan2((A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]).sum(), (A * B).sum()))
            else:                                        # else from the boxes' headings
                h1 = _world_heading(f1.pose, box.heading)
                dyaw = h1 - heading0.get(box.track_id, h1)
            M = np.eye(4)
            M[:2, :2] = [[np.cos(dyaw), -np.sin(dyaw)], [np.sin(dyaw), np.cos(dyaw)]]
            M[:3, 3] = (b - apply_rigid(M, a)).mean(axis=0)
        out[box.track_id] = (M, exact)
    return out


def pair_labels(f0: WaymoFrame, f1: WaymoFrame, tracks: dict[str, int], options: "WaymoOptions") -> dict:
    """Labels of frame f0's points for the pair (f0, f1): flow, validity, category, instance (module doc)."""
    T = relative_pose(f1.pose, f0.pose)
    p = f0.points
    flow = apply_rigid(T, p) - p                      # ego flow: the label of static points
    dt = (f1.timestamp_us - f0.timestamp_us) * 1e-6
    cls = f0.flow_class.astype(np.int64)
    nlz = f0.in_no_label_zone
    boxes0 = point_boxes(f0, options.instance_margin_m)
    members0 = members_by_box(boxes0, len(f0.boxes))
    instance = np.zeros(len(p), dtype=np.int16)
    category = waymo_category(f0.flow_class)
    v = f0.velocity.astype(np.float64)
    if options.flow_from == "reference":
        flow = flow + v / 10.0
    elif options.flow_from == "velocity":
        RT = np.eye(4)
        RT[:3, :3] = T[:3, :3]
        flow = flow + apply_rigid(RT, v * dt)
    if options.flow_from != "next_frame":
        valid = (cls >= 0) & ~nlz
    else:
        valid = (cls == 0) & ~nlz
        motions = box_motions(f0, f1, point_boxes(f1, options.instance_margin_m), dt)
        for box, members in zip(f0.boxes, members0):
            m = members[~nlz[members]]
            if not len(m):
                continue
            category[m] = _CLASS_LUT[box.label_type + 1]
            if box.track_id in motions:      # the box's motion t → t+1, from frame t+1's labels
                M = motions[box.track_id][0]
                flow[m] = apply_rigid(inverse_se3(f1.pose) @ M @ f0.pose, p[m]) - p[m]
                valid[m] = True
            # else: no labelled point of this box at t+1 (gone, or unseen): its motion is unknown, not valid
    for box, members in zip(f0.boxes, members0):
        if len(members):
            instance[members] = tracks.setdefault(box.track_id, len(tracks) + 1)
    return {schema.FLOW: flow.astype(np.float32), schema.FLOW_IS_VALID: valid, schema.FLOW_CATEGORY: category,
            schema.FLOW_INSTANCE: instance, schema.EGO_MOTION: T}


class TFRecordSegment:
    """A v1.4 segment: one TFRecord file of Frame records (``v2.ParquetSegment`` is the v2 layout's)."""

    layout = "v1.4"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.name = self.path.stem          # the output file's and the ground raster's name
        self.where = str(self.path)

    def stamps(self) -> tuple[str, list[int]]:
        """(context name, timestamps µs), checking every record's CRC and that the file is one segment."""
        from deltaflow.data.waymo import proto

        name, stamps = None, []
        for i, data in enumerate(read_records(self.path)):
            frame = proto.Frame.FromString(data)
            if name is None:
                name = frame.context.name
            elif frame.context.name != name:
                raise WaymoDataError(f"{self.path}: record {i}: context.name {frame.context.name!r} differs from the "
                                     f"first record's {name!r}: one file must hold one segment")
            stamps.append(int(frame.timestamp_micros))
        if not stamps:
            raise WaymoDataError(f"{self.path}: no records")
        return name, stamps

    def frames(self, stamps: list[int]) -> Iterator[WaymoFrame]:
        for i, data in enumerate(read_records(self.path)):
            yield decode_frame(data, f"{self.path}: record {i} (frame {stamps[i]})")

    def frame_where(self, i: int) -> str:
        return f"{self.path}: record {i}"


def convert_segment(segment, out_path: str | Path, options: WaymoOptions | None = None,
                    maps_dir: str | Path | None = None, on_frame: Callable[[], None] | None = None,
                    compression: str | None = None, trust_poses: bool = False) -> LogResult:
    """Write ``out_path`` for one segment (a .tfrecord path, a ``TFRecordSegment`` or a
    ``v2.ParquetSegment``). Raises WaymoDataError (nothing written), also for poses that do not fit the
    frames (:mod:`deltaflow.data.pose_check`, run on frames kept while the segment streams by, before the
    file is committed) unless ``trust_poses``."""
    options = options or WaymoOptions()
    seg = TFRecordSegment(segment) if isinstance(segment, (str, Path)) else segment
    name, stamps = seg.stamps()
    if len(stamps) < 2:
        raise WaymoDataError(f"{seg.where}: a single frame gives no flow pair; a segment needs at least two")
    raster = None
    raster_dir = None if maps_dir is None else Path(maps_dir) / seg.name
    if options.ground in ("auto", "map") and raster_dir is not None and raster_dir.is_dir():
        raster = HeightRaster.from_zeroflow_dir(raster_dir, WaymoDataError)
    elif options.ground == "map":
        raise WaymoDataError(f"{seg.where}: --ground map but no raster folder {raster_dir} (ground_height.npy + se2.json)")
    method = "none" if raster is not None else resolve_ground_method("auto" if options.ground in ("auto", "map")
                                                                      else options.ground)

    def frames():
        for i, f in enumerate(seg.frames(stamps)):
            ground = None
            if raster is not None:
                world = apply_rigid(f.pose, f.points) + f.map_pose_offset
                ground = raster.ground_mask(world, options.ground_threshold_m)
            yield Frame(f.points.astype(np.float32), f.pose, {schema.LIDAR_ID: np.zeros(len(f.points), np.uint8)},
                        ground=ground, where=f"{seg.frame_where(i)}: TOP points", precise=f.points, data=f)

    tracks: dict[str, int] = {}
    attrs = LogAttrs(source=f"waymo-open-{seg.layout}:{name}", gt_options=options.model_dump_json(),
                     source_num_sweeps=len(stamps), frame_rate_hz=NOMINAL_FRAME_RATE_HZ, has_eval_mask=False,
                     extra={"deltaflow_version": deltaflow.__version__})
    plan = LogPlan(where=seg.where, error=WaymoDataError, stamps=stamps, keys=stamps,
                   names=[f"#{i}" for i in range(len(stamps))], time_unit="us", attrs=attrs, frames=frames,
                   ground=GroundFit(method, options.ground_threshold_m, vary_seed=False),
                   labels=lambda cur, nxt, _: pair_labels(cur.data, nxt.data, tracks, options))
    return write_log(plan, out_path, trust_poses=trust_poses, compression=compression, on_frame=on_frame)
