"""Decode one Waymo ``Frame`` record: TOP LiDAR first return → vehicle-frame points with their flow labels.

Range images are zlib-compressed serialized ``MatrixFloat`` messages (``data`` row-major, ``shape.dims``
= [H, W, C]): the return image has channels range, intensity, elongation, no-label-zone; the flow
image (the scene-flow release, v1.4+: ``RangeImage.range_image_flow_compressed``, field 5) has vx, vy,
vz, class; the TOP pose image has roll, pitch, yaw, x, y, z per pixel. A pixel is a return when its
range is > 0 (as the official conversion does).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from google.protobuf.message import DecodeError
from zlib_ng import zlib_ng

from deltaflow.data.waymo import proto
from deltaflow.data.waymo.range_image import pixel_points
from deltaflow.data.waymo.tfrecord import WaymoDataError

FLOW_RELEASE_HINT = ("a scene-flow release record (v1.4 or later) has it; the perception release without flow "
                     "labels does not, nor do files rewritten by an older waymo-open-dataset whose RangeImage "
                     "lacks field 5 (it drops the field): re-download the scene-flow TFRecords")


@dataclass
class WaymoBox:
    track_id: str
    label_type: int
    center: np.ndarray     # (3,) vehicle frame
    lwh: np.ndarray        # (3,) length, width, height
    heading: float         # rad, about +z of the vehicle frame


@dataclass
class WaymoFrame:
    context_name: str
    timestamp_us: int
    pose: np.ndarray                 # (4, 4) world_SE3_vehicle
    points: np.ndarray               # (N, 3) float64, vehicle frame
    rows: np.ndarray                 # (N,) range-image pixel of each point
    cols: np.ndarray
    intensity: np.ndarray            # (N,) float32
    in_no_label_zone: np.ndarray     # (N,) bool
    velocity: np.ndarray | None      # (N, 3) float32 m/s (vehicle-frame axes), None without a flow image
    flow_class: np.ndarray | None    # (N,) int8: -1 no label, 0 background, 1 vehicle, 2 pedestrian, 3 sign, 4 cyclist
    boxes: list[WaymoBox] = field(default_factory=list)
    map_pose_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    point_boxes: dict = field(default_factory=dict, repr=False, compare=False)  # convert.point_boxes by margin


def decode_matrix(blob: bytes, where: str, channels: int | None = None) -> np.ndarray:
    """zlib + MatrixFloat → (H, W, C) float32. zlib-ng inflates the same bytes 2–15× faster than zlib (three
    images a frame: 9 ms → 2 ms)."""
    try:
        m = proto.MatrixFloat.FromString(zlib_ng.decompress(blob))
    except zlib_ng.error as err:
        raise WaymoDataError(f"{where}: not zlib data ({err})") from None
    except DecodeError:
        raise WaymoDataError(f"{where}: not a serialized MatrixFloat") from None
    dims = tuple(int(d) for d in m.shape.dims)
    data = np.asarray(m.data, dtype=np.float32)
    if len(dims) != 3 or int(np.prod(dims)) != data.size:
        raise WaymoDataError(f"{where}: shape {list(dims)} does not fit {data.size} values (expected [H, W, C])")
    if channels is not None and dims[2] != channels:
        raise WaymoDataError(f"{where}: {dims[2]} channels, expected {channels}")
    return data.reshape(dims)


def encode_matrix(array: np.ndarray, level: int = 6) -> bytes:
    m = proto.MatrixFloat()
    m.shape.dims.extend(int(d) for d in array.shape)
    m.data.extend(np.asarray(array, dtype=np.float32).reshape(-1).tolist())
    return zlib.compress(m.SerializeToString(), level)


def _matrix4(values, where: str) -> np.ndarray:
    if len(values) != 16:
        raise WaymoDataError(f"{where}: {len(values)} values, a 4×4 transform needs 16")
    return np.asarray(values, dtype=np.float64).reshape(4, 4)


def decode_frame(data: bytes, where: str, require_flow: bool = True) -> WaymoFrame:
    """Parse one record; ``where`` (file and record index) starts every error message."""
    try:
        frame = proto.Frame.FromString(data)
    except DecodeError:
        raise WaymoDataError(f"{where}: not a serialized waymo.open_dataset.Frame") from None
    if not frame.HasField("pose"):
        raise WaymoDataError(f"{where}: Frame.pose missing")
    pose = _matrix4(frame.pose.transform, f"{where}: Frame.pose")
    calib = [c for c in frame.context.laser_calibrations if c.name == proto.LASER_TOP]
    if not calib:
        raise WaymoDataError(f"{where}: Frame.context.laser_calibrations has no TOP entry")
    c = calib[0]
    lasers = [laser for laser in frame.lasers if laser.name == proto.LASER_TOP]
    if not lasers or not lasers[0].ri_return1.range_image_compressed:
        raise WaymoDataError(f"{where}: no TOP laser range image (Frame.lasers[TOP].ri_return1.range_image_compressed)")
    ri = lasers[0].ri_return1
    image = decode_matrix(ri.range_image_compressed, f"{where}: TOP ri_return1.range_image_compressed", 4)
    h = image.shape[0]
    if len(c.beam_inclinations) == h:
        incl = np.asarray(c.beam_inclinations, dtype=np.float64)
    elif len(c.beam_inclinations) == 0 and c.HasField("beam_inclination_min"):
        incl = uniform_inclinations(c.beam_inclination_min, c.beam_inclination_max, h)
    else:
        raise WaymoDataError(f"{where}: TOP calibration has {len(c.beam_inclinations)} beam_inclinations "
                             f"for a range image of {h} rows")
    extrinsic = _matrix4(c.extrinsic.transform, f"{where}: TOP laser_calibrations.extrinsic")
    pose_img = flow = None
    if ri.range_image_pose_compressed:
        pose_img = decode_matrix(ri.range_image_pose_compressed, f"{where}: TOP ri_return1.range_image_pose_compressed", 6)
    if ri.range_image_flow_compressed:
        flow = decode_matrix(ri.range_image_flow_compressed, f"{where}: TOP ri_return1.range_image_flow_compressed")
    elif require_flow:
        raise WaymoDataError(f"{where}: TOP ri_return1.range_image_flow_compressed (field 5) missing: "
                             f"{FLOW_RELEASE_HINT}")
    boxes = [WaymoBox(lab.id, int(lab.type), np.array([lab.box.center_x, lab.box.center_y, lab.box.center_z]),
                      np.array([lab.box.length, lab.box.width, lab.box.height]), float(lab.box.heading))
             for lab in frame.laser_labels]
    off = frame.map_pose_offset
    return frame_from_arrays(where, frame.context.name, int(frame.timestamp_micros), pose, image, incl, extrinsic,
                             pose_img, flow, boxes, np.array([off.x, off.y, off.z]))


def uniform_inclinations(lo: float, hi: float, height: int) -> np.ndarray:
    """Beams evenly spread over [lo, hi] when the calibration lists none (the official compute_inclination)."""
    return lo + (np.arange(height) + 0.5) * (hi - lo) / height


def frame_from_arrays(where: str, context_name: str, timestamp_us: int, pose: np.ndarray, image: np.ndarray,
                      inclinations: np.ndarray, extrinsic: np.ndarray, pose_image: np.ndarray | None,
                      flow: np.ndarray | None, boxes: list[WaymoBox], map_pose_offset=(0.0, 0.0, 0.0)) -> WaymoFrame:
    """The TOP first return's points and labels from decoded range images (both layouts end here)."""
    h, w, _ = image.shape
    rows, cols = np.nonzero(image[..., 0] > 0)
    pixel_pose = column_pose = None
    if pose_image is not None:
        if pose_image.shape[:2] != (h, w):
            raise WaymoDataError(f"{where}: TOP range_image_pose is {list(pose_image.shape[:2])}, range image {[h, w]}")
        if (pose_image == pose_image[:1]).all():     # one pose per column (its firing time): matrices per column
            column_pose = pose_image[0]
        else:
            pixel_pose = pose_image[rows, cols]
    points = pixel_points(rows, cols, image[rows, cols, 0], inclinations, w, extrinsic, pixel_pose, pose,
                          column_pose=column_pose)
    velocity = flow_class = None
    if flow is not None:
        if flow.shape[:2] != (h, w) or flow.shape[2] < 4:
            raise WaymoDataError(f"{where}: TOP range_image_flow is {list(flow.shape)}; expected [{h}, {w}, 4] "
                                 f"(vx, vy, vz, class)")
        velocity = flow[rows, cols, :3]
        raw_class = flow[rows, cols, 3]
        bad = ~((raw_class >= -1.0) & (raw_class <= 4.0) & (raw_class == np.rint(raw_class)))   # not -1..4 (or NaN)
        if bad.any():
            raise WaymoDataError(f"{where}: TOP range_image_flow class {float(raw_class[bad][0]):g} is not "
                                 f"one of -1..4 (the v1.4 flow classes)")
        flow_class = raw_class.astype(np.int8)
    return WaymoFrame(
        context_name=context_name, timestamp_us=int(timestamp_us), pose=pose, points=points, rows=rows, cols=cols,
        intensity=image[rows, cols, 1], in_no_label_zone=image[rows, cols, 3] == 1.0, velocity=velocity,
        flow_class=flow_class, boxes=boxes, map_pose_offset=np.asarray(map_pose_offset, dtype=np.float64))
