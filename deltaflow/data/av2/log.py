"""Read one raw Argoverse 2 sensor log (official layout) with pyarrow.

Layout (``<log_dir>/``): ``sensors/lidar/<timestamp_ns>.feather`` (x, y, z in the ego frame, both
lidars merged), ``city_SE3_egovehicle.feather``, optional ``calibration/egovehicle_SE3_sensor.feather``,
``annotations.feather`` (cuboids in the ego frame of their timestamp) and ``map/`` (ground-height
raster + Sim(2) json). Every error is an :class:`AV2LogError` naming the log, the file and the field.

Checks beyond the layout: two lidar files with one timestamp, a sweep with NaN/Inf, implausible
(beyond a few km) or all-zero points, a pose file with two different rows for one timestamp
(identical rows are merged) or a non-unit quaternion, and a sweep without a pose are errors; sweep
timing (gaps split the log) is checked by :attr:`AV2Log.timing`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.checks import SweepTiming, check_coordinates, sweep_timing
from deltaflow.geometry import quat_to_rotation, se3_from_rt

logger = logging.getLogger(__name__)

LIDAR_COLUMNS = ("x", "y", "z", "intensity", "laser_number", "offset_ns")
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
CUBOID_COLUMNS = (
    "timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
    "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m",
)


class AV2LogError(ValueError):
    """A raw log that cannot be used; the message names the log, the file and the field."""


@dataclass
class LidarSweep:
    """One lidar sweep, points in the ego frame at ``timestamp_ns``."""

    timestamp_ns: int
    points_ego: np.ndarray     # (N, 3) float32
    intensity: np.ndarray      # (N,) uint8
    laser_number: np.ndarray   # (N,) uint8; 0-31 up lidar, 32-63 down lidar
    offset_ns: np.ndarray      # (N,) int32 time offset within the sweep


@dataclass
class Cuboids:
    """Cuboids of one timestamp, in annotation-file order, poses in that timestamp's ego frame."""

    track_uuid: np.ndarray     # (K,) str
    category: np.ndarray       # (K,) str
    size_lwh: np.ndarray       # (K, 3) float64 length, width, height
    quat_wxyz: np.ndarray      # (K, 4) float64
    translation: np.ndarray    # (K, 3) float64 box centre
    num_interior_pts: np.ndarray | None  # (K,) int64, None when the file lacks the column

    def __len__(self) -> int:
        return len(self.track_uuid)

    def select(self, keep: np.ndarray) -> "Cuboids":
        nip = None if self.num_interior_pts is None else self.num_interior_pts[keep]
        return Cuboids(self.track_uuid[keep], self.category[keep], self.size_lwh[keep],
                       self.quat_wxyz[keep], self.translation[keep], nip)

    @staticmethod
    def empty() -> "Cuboids":
        return Cuboids(np.array([], dtype=object), np.array([], dtype=object), np.zeros((0, 3)),
                       np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64))


def _read_table(path: Path, log_id: str, columns: tuple[str, ...], what: str) -> pa.Table:
    if not path.is_file():
        raise AV2LogError(f"log {log_id}: missing {what} file {path}")
    try:
        table = feather.read_table(path)
    except Exception as err:  # pyarrow raises several types for corrupt files
        raise AV2LogError(f"log {log_id}: cannot read {what} file {path}: {err}") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise AV2LogError(
            f"log {log_id}: {path} lacks column(s) {', '.join(missing)} "
            f"(has {', '.join(table.column_names)})"
        )
    return table


def _col(table: pa.Table, name: str, dtype) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(dtype, copy=False)


class AV2Log:
    """Lazy reader of one log folder. ``allow_missing_annotations`` treats a missing
    ``annotations.feather`` as "no objects" (every point static); otherwise it is an error."""

    def __init__(self, log_dir: str | Path, allow_missing_annotations: bool = False):
        self.log_dir = Path(log_dir)
        self.log_id = self.log_dir.name
        self.allow_missing_annotations = allow_missing_annotations
        if not self.log_dir.is_dir():
            raise AV2LogError(f"log {self.log_id}: {self.log_dir} is not a directory")

    # --- lidar -----------------------------------------------------------------------------
    @cached_property
    def lidar_timestamps(self) -> list[int]:
        """Sweep timestamps (ns), numerically sorted."""
        lidar_dir = self.log_dir / "sensors" / "lidar"
        if not lidar_dir.is_dir():
            raise AV2LogError(f"log {self.log_id}: missing lidar folder {lidar_dir}")
        file_of: dict[int, Path] = {}
        for p in sorted(lidar_dir.glob("*.feather")):
            if not p.stem.isdigit():
                raise AV2LogError(f"log {self.log_id}: lidar file {p} is not named <timestamp_ns>.feather")
            if int(p.stem) in file_of:  # e.g. a copy with a leading zero
                raise AV2LogError(f"log {self.log_id}: lidar files {file_of[int(p.stem)]} and {p.name} have the "
                                  f"same timestamp {int(p.stem)}")
            file_of[int(p.stem)] = p
        if not file_of:
            raise AV2LogError(f"log {self.log_id}: no sweeps in {lidar_dir}")
        return sorted(file_of)

    @cached_property
    def timing(self) -> SweepTiming:
        """Segments of the sweep sequence (a gap splits the log); raises for too-close sweeps."""
        stamps = self.lidar_timestamps
        return sweep_timing(stamps, lambda i: f"{stamps[i]}", lambda dt: f"{dt / 1e6:.1f} ms",
                            f"log {self.log_id} ({self.log_dir / 'sensors' / 'lidar'})", AV2LogError)

    def lidar_path(self, timestamp_ns: int) -> Path:
        return self.log_dir / "sensors" / "lidar" / f"{timestamp_ns}.feather"

    def read_sweep(self, timestamp_ns: int) -> LidarSweep:
        path = self.lidar_path(timestamp_ns)
        table = _read_table(path, self.log_id, LIDAR_COLUMNS, "lidar")
        if table.num_rows == 0:
            raise AV2LogError(f"log {self.log_id}: sweep {timestamp_ns} ({path}) has no points")
        # Points are stored as float16; av2 casts them to float32 (as we do).
        xyz = np.stack([_col(table, c, np.float32) for c in ("x", "y", "z")], axis=1)
        if not np.isfinite(xyz).all():
            bad = int((~np.isfinite(xyz)).any(axis=1).sum())
            raise AV2LogError(f"log {self.log_id}: sweep {timestamp_ns} ({path}): {bad} points with NaN/Inf in x, y or z")
        check_coordinates(xyz, f"log {self.log_id}: sweep {timestamp_ns} ({path})",
                          ": not metres in the ego frame (a corrupt sweep?)", AV2LogError)
        return LidarSweep(
            timestamp_ns=timestamp_ns,
            points_ego=np.ascontiguousarray(xyz),
            intensity=_col(table, "intensity", np.uint8),
            laser_number=_col(table, "laser_number", np.uint8),
            offset_ns=_col(table, "offset_ns", np.int32),
        )

    # --- poses -----------------------------------------------------------------------------
    @cached_property
    def _poses(self) -> tuple[dict[int, int], np.ndarray, np.ndarray]:
        path = self.log_dir / "city_SE3_egovehicle.feather"
        table = _read_table(path, self.log_id, POSE_COLUMNS, "ego pose")
        stamps = _col(table, "timestamp_ns", np.int64)
        quat = np.stack([_col(table, c, np.float64) for c in ("qw", "qx", "qy", "qz")], axis=1)
        trans = np.stack([_col(table, c, np.float64) for c in ("tx_m", "ty_m", "tz_m")], axis=1)
        if not (np.isfinite(quat).all() and np.isfinite(trans).all()):
            raise AV2LogError(f"log {self.log_id}: {path} has NaN/Inf in a pose column")
        norm_error = np.abs(np.linalg.norm(quat, axis=1) - 1.0)
        if (norm_error > 1e-3).any():
            i = int(np.argmax(norm_error))
            raise AV2LogError(f"log {self.log_id}: {path}: timestamp {stamps[i]}: quaternion qw, qx, qy, qz has norm "
                              f"{np.linalg.norm(quat[i]):.6f}, not 1")
        return self._unique_pose_rows(path, stamps, quat, trans), quat, trans

    def _unique_pose_rows(self, path: Path, stamps: np.ndarray, quat: np.ndarray, trans: np.ndarray) -> dict[int, int]:
        """Timestamp → row. Identical duplicated rows are merged; different ones are an error (we
        cannot tell which is right, and taking either would silently move every label)."""
        row_of: dict[int, int] = {}
        merged = 0
        for i, t in enumerate(stamps.tolist()):
            j = row_of.setdefault(t, i)
            if j == i:
                continue
            row_i, row_j = np.r_[quat[i], trans[i]], np.r_[quat[j], trans[j]]
            differ = [c for c, same in zip(POSE_COLUMNS[1:], row_i == row_j) if not same]
            if differ:
                raise AV2LogError(f"log {self.log_id}: {path}: timestamp {t} has two different poses (rows {j} and {i} "
                                  f"differ in {', '.join(differ)})")
            merged += 1
        if merged:
            logger.info("log %s: %s: merged %d duplicated identical pose rows", self.log_id, path, merged)
        return row_of

    def pose_qt(self, timestamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw (quaternion wxyz, translation) of ``city_SE3_ego`` at a sweep timestamp (float64)."""
        row_of, quat, trans = self._poses
        if timestamp_ns not in row_of:
            raise AV2LogError(
                f"log {self.log_id}: {self.log_dir / 'city_SE3_egovehicle.feather'} has no pose for "
                f"sweep {timestamp_ns}"
            )
        i = row_of[timestamp_ns]
        return quat[i], trans[i]

    def check_poses(self) -> None:
        """Every sweep has a pose (else an error naming the sweeps without one)."""
        row_of = self._poses[0]
        missing = [t for t in self.lidar_timestamps if t not in row_of]
        if missing:
            shown = ", ".join(str(t) for t in missing[:3]) + (" …" if len(missing) > 3 else "")
            raise AV2LogError(f"log {self.log_id}: {self.log_dir / 'city_SE3_egovehicle.feather'} has no pose for "
                              f"{len(missing)} of {len(self.lidar_timestamps)} sweeps: {shown} (first: "
                              f"{self.lidar_path(missing[0])})")

    def city_SE3_ego(self, timestamp_ns: int) -> np.ndarray:
        """(4, 4) float64 ego → city pose at a sweep timestamp."""
        q, t = self.pose_qt(timestamp_ns)
        return se3_from_rt(quat_to_rotation(*q), t)

    # --- calibration (optional) ------------------------------------------------------------
    def has_sensor(self, sensor_name: str) -> bool:
        """The log has a calibration file that names ``sensor_name``."""
        path = self.log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
        if not path.is_file():
            return False
        return sensor_name in _read_table(path, self.log_id, ("sensor_name",), "calibration").column(
            "sensor_name").to_pylist()

    def ego_SE3_sensor(self, sensor_name: str) -> np.ndarray | None:
        """(4, 4) float64 extrinsics of ``sensor_name`` (e.g. ``up_lidar``), None without calibration."""
        path = self.log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
        if not path.is_file():
            return None
        table = _read_table(path, self.log_id, ("sensor_name", *POSE_COLUMNS[1:]), "calibration")
        names = table.column("sensor_name").to_pylist()
        if sensor_name not in names:
            raise AV2LogError(f"log {self.log_id}: {path} has no sensor {sensor_name!r} (has {names})")
        i = names.index(sensor_name)
        q = [table.column(c)[i].as_py() for c in ("qw", "qx", "qy", "qz")]
        t = [table.column(c)[i].as_py() for c in ("tx_m", "ty_m", "tz_m")]
        return se3_from_rt(quat_to_rotation(*q), t)

    # --- annotations -----------------------------------------------------------------------
    @property
    def annotations_path(self) -> Path:
        return self.log_dir / "annotations.feather"

    @property
    def has_annotations(self) -> bool:
        return self.annotations_path.is_file()

    @cached_property
    def _cuboids_by_timestamp(self) -> dict[int, Cuboids]:
        if not self.has_annotations:
            if self.allow_missing_annotations:
                return {}
            raise AV2LogError(
                f"log {self.log_id}: missing annotations file {self.annotations_path} (pass "
                f"allow_missing_annotations / --allow-missing-annotations to treat it as 'no objects')"
            )
        table = _read_table(self.annotations_path, self.log_id, CUBOID_COLUMNS, "annotations")
        stamps = _col(table, "timestamp_ns", np.int64)
        uuid = np.asarray(table.column("track_uuid").to_pylist(), dtype=object)
        cat = np.asarray(table.column("category").to_pylist(), dtype=object)
        size = np.stack([_col(table, c, np.float64) for c in ("length_m", "width_m", "height_m")], axis=1)
        quat = np.stack([_col(table, c, np.float64) for c in ("qw", "qx", "qy", "qz")], axis=1)
        trans = np.stack([_col(table, c, np.float64) for c in ("tx_m", "ty_m", "tz_m")], axis=1)
        nip = _col(table, "num_interior_pts", np.int64) if "num_interior_pts" in table.column_names else None
        unknown = sorted({str(c) for c in cat} - set(CATEGORY_TO_INDEX))
        if unknown:
            raise AV2LogError(f"log {self.log_id}: {self.annotations_path} column category has unknown AV2 "
                              f"categories {', '.join(unknown)}")
        for name, arr in (("size", size), ("quaternion", quat), ("translation", trans)):
            if not np.isfinite(arr).all():
                raise AV2LogError(f"log {self.log_id}: {self.annotations_path} has NaN/Inf in a cuboid {name} column")
        out = {}
        # Stable sort keeps the file order of boxes within a timestamp (later boxes overwrite earlier).
        order = np.argsort(stamps, kind="stable")
        splits = np.flatnonzero(np.diff(stamps[order])) + 1
        for rows in np.split(order, splits):
            if len(rows):
                sel = Cuboids(uuid[rows], cat[rows], size[rows], quat[rows], trans[rows],
                              None if nip is None else nip[rows])
                out[int(stamps[rows[0]])] = sel
        return out

    def cuboids(self, timestamp_ns: int) -> Cuboids:
        """Cuboids annotated at a sweep (empty when none, or when annotations are allowed missing)."""
        return self._cuboids_by_timestamp.get(timestamp_ns, Cuboids.empty())

    @cached_property
    def track_uuids(self) -> np.ndarray:
        """Every track of the log, sorted; instance id = 1 + position here (0 = no instance)."""
        tracks = sorted({str(u) for c in self._cuboids_by_timestamp.values() for u in c.track_uuid})
        if len(tracks) > np.iinfo(np.int16).max - 1:
            raise AV2LogError(f"log {self.log_id}: {len(tracks)} tracks do not fit the int16 instance id")
        return np.asarray(tracks, dtype=object)

    # --- map -------------------------------------------------------------------------------
    def ground_map(self):
        from deltaflow.data.ground.raster import HeightRaster

        return HeightRaster.from_av2_map_dir(self.log_dir / "map", self.log_id)
