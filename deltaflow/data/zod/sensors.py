"""Our readers of one ZOD sequence's files: the LiDAR scans (``.npy`` records), the calibration, the ego
motion (``ego_motion.json``, the devkit's light-weight oxts) and the object annotations. Each bad file
is one ``ZodError`` line naming it, the frame and the field.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from deltaflow.data.zod.records import ZodError, read_json, time_us
from deltaflow.geometry import interpolate_rigid

# The fields of a scan and their dtypes, as ZOD writes them (timestamp: µs after the scan's core time).
SCAN_FIELDS = {"x": np.float32, "y": np.float32, "z": np.float32, "timestamp": np.int64, "intensity": np.uint8,
               "diode_index": np.uint8}
# Returns off the car itself: inside this LiDAR-frame box, open faces (the devkit drops them on reading).
EGO_RETURNS_BOX = np.array([[-1.5, -3.0, -1.5], [1.5, 3.0, 0.5]])


@dataclass
class LidarScan:
    points: np.ndarray       # (N, 3) float32, LiDAR frame
    offset_us: np.ndarray    # (N,) int64, each point's time after the core time
    diode: np.ndarray        # (N,) uint8
    core_us: int             # the scan's core time (from the file name, as the devkit takes it)


def read_scan(path: Path, frame: str, remove_ego_returns: bool = True) -> LidarScan:
    """A scan file; ``frame`` names the frame in messages."""
    if not path.is_file():
        raise ZodError(f"{path}: missing LiDAR scan ({frame})")
    core_us = time_us(path.stem.split("_")[-1], f"{path}: the time in the file name ({frame})")
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as err:
        raise ZodError(f"{path}: not a readable .npy scan ({frame}; truncated?): {err}") from None
    names = data.dtype.names or ()
    if not names:
        raise ZodError(f"{path}: a scan must hold records with fields {', '.join(SCAN_FIELDS)} ({frame}), got "
                       f"a plain {data.dtype} array")
    unknown = [n for n in names if n not in SCAN_FIELDS]
    if unknown:
        raise ZodError(f"{path}: unknown field {unknown[0]!r} ({frame}; known: {', '.join(SCAN_FIELDS)})")
    for name, dtype in SCAN_FIELDS.items():
        if name not in names:
            raise ZodError(f"{path}: field {name!r} missing ({frame}; has {', '.join(names)})")
        if data.dtype[name] != np.dtype(dtype):
            raise ZodError(f"{path}: field {name!r} is {data.dtype[name]}, ZOD writes {np.dtype(dtype)} ({frame})")
    points = np.column_stack([data["x"], data["y"], data["z"]])
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ZodError(f"{path} ({frame}): {int(bad.sum())} of {len(points)} points have NaN/Inf in field x, y or z "
                       f"(first: point {int(np.flatnonzero(bad)[0])})")
    keep = slice(None)
    if remove_ego_returns:
        lo, hi = EGO_RETURNS_BOX
        keep = ~np.all((points > lo) & (points < hi), axis=1)
    return LidarScan(points[keep], data["timestamp"][keep].astype(np.int64), data["diode_index"][keep], core_us)


def _matrix(value, path: Path, field: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ZodError(f"{path}: field {field!r} is not numeric") from None
    if m.shape != shape:
        raise ZodError(f"{path}: field {field!r} has shape {m.shape}, expected {shape}")
    if not np.isfinite(m).all():
        raise ZodError(f"{path}: field {field!r} holds NaN/Inf")
    return m


def read_lidar_extrinsics(path: Path) -> np.ndarray:
    """ego_SE3_lidar of ``calibration.json`` (``FC.lidar_extrinsics``)."""
    calib = read_json(path, "calibration")
    fc = calib.get("FC") if isinstance(calib, dict) else None
    if not isinstance(fc, dict) or "lidar_extrinsics" not in fc:
        raise ZodError(f"{path}: field 'FC.lidar_extrinsics' missing")
    return _matrix(fc["lidar_extrinsics"], path, "FC.lidar_extrinsics", (4, 4))


class EgoMotion:
    """world_SE3_ego over time (``ego_motion.json``): between two samples the devkit's interpolation,
    linear in position and slerp in rotation; at a sample, the sample."""

    def __init__(self, path: Path):
        data = read_json(path, "ego motion")
        for key in ("poses", "timestamps"):
            if not isinstance(data, dict) or key not in data:
                raise ZodError(f"{path}: field {key!r} missing")
        self.path = path
        self.timestamps = _matrix(data["timestamps"], path, "timestamps", (len(data["timestamps"]),))
        self.poses = _matrix(data["poses"], path, "poses", (len(self.timestamps), 4, 4))
        if len(self.timestamps) < 2 or (np.diff(self.timestamps) <= 0).any():
            raise ZodError(f"{path}: field 'timestamps' must hold ≥ 2 strictly increasing times")

    def pose_at(self, t_us: int, frame: str) -> np.ndarray:
        t = t_us / 1e6                      # the devkit's datetime.timestamp(): the same float
        ts = self.timestamps
        if not ts[0] <= t <= ts[-1]:
            raise ZodError(f"{self.path}: {frame} at {t:.6f} s lies outside the ego motion's "
                           f"[{ts[0]:.6f}, {ts[-1]:.6f}] s (field 'timestamps')")
        exact = np.flatnonzero(ts == t)
        if len(exact):
            return self.poses[exact[0]].copy()
        i = int(np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1))
        return interpolate_rigid(self.poses[i - 1], self.poses[i], (t - ts[i - 1]) / (ts[i] - ts[i - 1]))


@dataclass
class ObjectBox:
    """One annotated object with a 3D box (LiDAR frame at the keyframe time)."""

    uuid: str
    name: str                 # ZOD class ("Vehicle", "Pedestrian", …; "Unclear" for Inconclusive)
    object_type: str | None
    with_rider: bool | None
    unclear: bool
    lidar_SE3_box: np.ndarray
    size_lwh: np.ndarray


def read_objects(path: Path) -> list[ObjectBox]:
    """The 3D boxes of an ``object_detection`` annotation file (objects without one are left out, as the
    devkit gives them ``box3d = None``)."""
    rows = read_json(path, "object annotation")
    if not isinstance(rows, list):
        raise ZodError(f"{path}: an object annotation file holds a JSON list")
    out = []
    for j, row in enumerate(rows):
        props = row.get("properties") if isinstance(row, dict) else None
        if not isinstance(props, dict):
            raise ZodError(f"{path}: object {j}: field 'properties' missing")
        for key in ("annotation_uuid", "class"):
            if key not in props:
                raise ZodError(f"{path}: object {j}: field 'properties.{key}' missing")
        if "location_3d" not in props:
            continue
        where = f"{path}: object {j} ({props['annotation_uuid']})"
        try:
            center = np.asarray(props["location_3d"]["coordinates"], dtype=np.float64)
            size = np.array([props[f"size_3d_{k}"] for k in ("length", "width", "height")], dtype=np.float64)
            q = [props[f"orientation_3d_q{k}"] for k in "wxyz"]
        except KeyError as err:
            raise ZodError(f"{where}: field {err.args[0]!r} missing") from None
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        pose[:3, 3] = center
        if center.shape != (3,) or not (np.isfinite(pose).all() and np.isfinite(size).all()):
            raise ZodError(f"{where}: field 'location_3d', 'size_3d_*' or 'orientation_3d_*' is not a finite box")
        name, obj_type = props["class"], props.get("type")
        out.append(ObjectBox(uuid=str(props["annotation_uuid"]), name="Unclear" if name == "Inconclusive" else name,
                             object_type=obj_type, with_rider=None if "with_rider" not in props
                             else props["with_rider"] == "True",
                             unclear="Inconclusive" in (name, obj_type) or bool(props.get("unclear", False)),
                             lidar_SE3_box=pose, size_lwh=size))
    return out
