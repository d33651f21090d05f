"""Our reader of a nuScenes dataroot: the JSON tables of one version and the LIDAR_TOP ``.pcd.bin`` files.

nuscenes-devkit pins numpy < 2, so it is not a dependency; tests/data/nuscenes checks this reader
against it (``NuScenes``, ``get_sample_data``, ``LidarPointCloud.from_file``) on simulated dataroots.
Only what scene flow needs is read: scenes, samples, LIDAR_TOP sample_data with their ego poses and
calibration, and the sample annotations with their instance, category and attributes. Every error
is a :class:`NuScenesError` naming the file, the record and the field.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deltaflow.data.nuscenes.categories import av2_category
from deltaflow.data.nuscenes.splits import check_version
from deltaflow.geometry import quat_to_rotation, se3_from_rt

CHANNEL = "LIDAR_TOP"
PCD_COLUMNS = 5   # x, y, z, intensity, ring index (float32)
# A LIDAR_TOP sweep is a full turn: a file cut at a whole record still holds only its first firings,
# over a narrow sector. Coverage is counted in 10° sectors.
AZIMUTH_SECTORS = 36
MIN_SECTORS = 27   # three quarters of the turn

# table → fields this reader uses (the devkit needs all 13 tables to load, so all must exist).
FIELDS: dict[str, tuple[str, ...]] = {
    "category": ("token", "name"),
    "attribute": ("token", "name"),
    "visibility": ("token",),
    "instance": ("token", "category_token"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation"),
    "ego_pose": ("token", "timestamp", "rotation", "translation"),
    "log": ("token",),
    "scene": ("token", "name", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                    "is_key_frame", "filename"),
    "sample_annotation": ("token", "sample_token", "instance_token", "attribute_tokens", "translation", "size",
                          "rotation", "prev", "next", "num_lidar_pts"),
    "map": ("token",),
}


class NuScenesError(ValueError):
    """A dataroot that cannot be used; the message names the file, the record and the field."""


@dataclass
class Sweep:
    """One LIDAR_TOP sample_data: its file, time (µs) and poses (float64)."""

    token: str
    timestamp_us: int
    path: Path
    is_key_frame: bool
    sample_token: str
    world_SE3_ego: np.ndarray
    ego_SE3_sensor: np.ndarray


@dataclass
class Box:
    """One sample annotation: global pose, size (length, width, height) and the instance's next box."""

    instance_token: str
    category: str                  # nuScenes class
    av2_category: str
    world_SE3_box: np.ndarray
    size_lwh: np.ndarray
    num_lidar_pts: int
    next_world_SE3_box: np.ndarray | None   # the instance's next annotation (None: its track ends here)
    next_timestamp_us: int | None
    velocity: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))   # world m/s, the devkits' box_velocity


def _pose(record: dict, table: str, where: Path, error: type[ValueError] = NuScenesError) -> np.ndarray:
    try:
        q = np.asarray(record["rotation"], dtype=np.float64)
        t = np.asarray(record["translation"], dtype=np.float64)
        if q.shape != (4,) or t.shape != (3,) or not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise ValueError
    except (TypeError, ValueError):
        raise error(f"{where}: {table} record {record.get('token')}: rotation must be 4 numbers (w, x, y, z) "
                            f"and translation 3, got {record.get('rotation')!r}, {record.get('translation')!r}") from None
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise error(f"{where}: {table} record {record['token']}: rotation quaternion has norm {norm:.6f}, not 1")
    return se3_from_rt(quat_to_rotation(*(q / norm)), t)


class NuScenesTables:
    """The tables of ``dataroot/version`` (loaded once; records by token). A dataset of the same schema
    (MAN TruckScenes) subclasses it with its own table fields, error, versions and class map."""

    DATASET = "nuScenes"
    FIELDS = FIELDS
    error: type[ValueError] = NuScenesError
    check_version = staticmethod(check_version)
    av2_category = staticmethod(av2_category)

    def __init__(self, dataroot: str | Path, version: str):
        self.dataroot = Path(dataroot)
        self.version = self.check_version(version)
        if not self.dataroot.is_dir():
            raise self.error(f"{self.dataroot}: {self.DATASET} dataroot not found (the folder holding samples/, sweeps/ "
                                f"and {version}/)")
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            found = sorted(p.name for p in self.dataroot.glob("v1.0-*") if p.is_dir())
            raise self.error(f"{self.dataroot}: no {version}/ folder of tables (wrong --version?); "
                                f"found: {', '.join(found) or 'no v1.0-* folder'}")
        self.rows: dict[str, list[dict]] = {name: self._load(name) for name in self.FIELDS}
        self.by_token = {name: {r["token"]: r for r in rows} for name, rows in self.rows.items()}

    def _load(self, name: str) -> list[dict]:
        path = self.table_dir / f"{name}.json"
        if not path.is_file():
            raise self.error(f"{path}: missing table {name!r} (a {self.DATASET} {self.version} folder has "
                             f"{', '.join(f'{n}.json' for n in self.FIELDS)})")
        try:
            rows = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise self.error(f"{path}: table {name!r} is not readable JSON: {err}") from None
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise self.error(f"{path}: table {name!r} must be a JSON list of records")
        for r in rows:
            missing = [f for f in self.FIELDS[name] if f not in r]
            if missing:
                raise self.error(f"{path}: record {r.get('token', '?')}: missing field {missing[0]!r}")
        return rows

    def get(self, table: str, token: str, referrer: str = "") -> dict:
        try:
            return self.by_token[table][token]
        except KeyError:
            raise self.error(f"{self.table_dir / (table + '.json')}: no record {token!r}"
                                f"{f' (referenced by {referrer})' if referrer else ''}") from None

    # --- scenes ----------------------------------------------------------------------------
    @property
    def scene_names(self) -> list[str]:
        return [s["name"] for s in self.rows["scene"]]

    def scene(self, name: str) -> dict:
        for s in self.rows["scene"]:
            if s["name"] == name:
                return s
        raise self.error(f"{self.table_dir / 'scene.json'}: no scene named {name!r}")

    def _lidar_calibrations(self, channel: str) -> set[str]:
        sensors = {s["token"] for s in self.rows["sensor"] if s["channel"] == channel}
        return {c["token"] for c in self.rows["calibrated_sensor"] if c["sensor_token"] in sensors}

    def lidar_sweeps(self, channel: str = CHANNEL) -> dict[str, list[Sweep]]:
        """scene token → the sweeps of LiDAR ``channel`` (keyframes and the rest) in time order."""
        calib = self._lidar_calibrations(channel)
        where = self.table_dir / "sample_data.json"
        out: dict[str, list[Sweep]] = {}
        for sd in self.rows["sample_data"]:
            if sd["calibrated_sensor_token"] not in calib:
                continue
            ref = f"sample_data {sd['token']}"
            sample = self.get("sample", sd["sample_token"], ref)
            ego = self.get("ego_pose", sd["ego_pose_token"], ref)
            cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"], ref)
            out.setdefault(sample["scene_token"], []).append(Sweep(
                token=sd["token"], timestamp_us=int(sd["timestamp"]), path=self.dataroot / sd["filename"],
                is_key_frame=bool(sd["is_key_frame"]), sample_token=sd["sample_token"],
                world_SE3_ego=_pose(ego, "ego_pose", self.table_dir / "ego_pose.json", self.error),
                ego_SE3_sensor=_pose(cs, "calibrated_sensor", self.table_dir / "calibrated_sensor.json", self.error)))
        for sweeps in out.values():
            sweeps.sort(key=lambda s: s.timestamp_us)
            if sweeps and not any(s.is_key_frame for s in sweeps):
                raise self.error(f"{where}: scene of sample {sweeps[0].sample_token} has no {channel} keyframe")
        return out

    def boxes(self, sample_token: str) -> list[Box]:
        """The annotations of one sample, in table order."""
        return self._boxes_by_sample().get(sample_token, [])

    def _boxes_by_sample(self) -> dict[str, list[Box]]:
        if hasattr(self, "_box_cache"):
            return self._box_cache
        where = self.table_dir / "sample_annotation.json"
        attr_name = {a["token"]: a["name"] for a in self.rows["attribute"]}
        out: dict[str, list[Box]] = {}
        for ann in self.rows["sample_annotation"]:
            ref = f"sample_annotation {ann['token']}"
            inst = self.get("instance", ann["instance_token"], ref)
            name = self.get("category", inst["category_token"], f"instance {inst['token']}")["name"]
            try:
                attrs = [attr_name[a] for a in ann["attribute_tokens"]]
                category = self.av2_category(name, attrs)
            except KeyError as err:
                raise self.error(f"{where}: {ref}: attribute token {err} is not in attribute.json") from None
            except ValueError as err:
                raise self.error(f"{where}: {ref}: {err}") from None
            size = np.asarray(ann["size"], dtype=np.float64)
            if size.shape != (3,) or not (size > 0).all():
                raise self.error(f"{where}: {ref}: size must be 3 positive numbers (w, l, h), got {ann['size']!r}")
            nxt = self.get("sample_annotation", ann["next"], ref) if ann["next"] else None
            out.setdefault(ann["sample_token"], []).append(Box(
                instance_token=ann["instance_token"], category=name, av2_category=category,
                world_SE3_box=_pose(ann, "sample_annotation", where, self.error), size_lwh=size[[1, 0, 2]],
                num_lidar_pts=int(ann["num_lidar_pts"]),
                next_world_SE3_box=None if nxt is None else _pose(nxt, "sample_annotation", where, self.error),
                next_timestamp_us=None if nxt is None else int(self.get("sample", nxt["sample_token"], ref)["timestamp"]),
                velocity=self._box_velocity(ann, ref)))
        self._box_cache = out
        return out

    def _box_velocity(self, ann: dict, ref: str, max_time_diff_s: float = 1.5) -> np.ndarray:
        """The devkits' ``box_velocity``: centre difference over the prev and next annotations (or this and
        the one that exists) by their samples' times; NaN for a lone box or a gap over 1.5 s (3 s centred)."""
        first = self.get("sample_annotation", ann["prev"], ref) if ann["prev"] else ann
        last = self.get("sample_annotation", ann["next"], ref) if ann["next"] else ann
        if first is last:
            return np.full(3, np.nan)
        seconds = [1e-6 * self.get("sample", a["sample_token"], ref)["timestamp"] for a in (first, last)]
        span = seconds[1] - seconds[0]
        if span > max_time_diff_s * (2 if ann["prev"] and ann["next"] else 1):
            return np.full(3, np.nan)
        return (np.array(last["translation"], dtype=np.float64) - np.array(first["translation"], dtype=np.float64)) / span


def sensor_to_ego(points_sensor: np.ndarray, ego_SE3_sensor: np.ndarray) -> np.ndarray:
    """float32 sensor-frame points (N, ≥3) → float32 ego frame, in float64 arithmetic: the one
    conversion the simulator and this reader share, so their points agree bit for bit."""
    from deltaflow.geometry import transform_points

    return transform_points(ego_SE3_sensor, np.asarray(points_sensor)[:, :3].astype(np.float64)).astype(np.float32)


def read_pcd_bin(path: str | Path) -> np.ndarray:
    """(N, 5) float32 rows x, y, z, intensity, ring of a LIDAR_TOP file (sensor frame)."""
    path = Path(path)
    if not path.is_file():
        raise NuScenesError(f"{path}: missing LIDAR_TOP point file (named by sample_data.json)")
    data = np.fromfile(path, dtype=np.float32)
    if data.size % PCD_COLUMNS:
        raise NuScenesError(f"{path}: {path.stat().st_size} bytes is not a whole number of 5-float32 records "
                            f"(x, y, z, intensity, ring: 20 bytes each): truncated file?")
    rows = data.reshape(-1, PCD_COLUMNS)
    if not np.isfinite(rows[:, :3]).all():
        bad = int((~np.isfinite(rows[:, :3])).any(axis=1).sum())
        raise NuScenesError(f"{path}: {bad} of {len(rows)} points have NaN/Inf coordinates")
    azimuth = np.arctan2(rows[:, 1], rows[:, 0])
    sectors = np.unique(np.floor((azimuth + np.pi) / (2 * np.pi) * AZIMUTH_SECTORS).astype(int) % AZIMUTH_SECTORS)
    if len(sectors) < MIN_SECTORS:
        raise NuScenesError(f"{path}: its {len(rows):,} points cover {len(sectors) * 360 // AZIMUTH_SECTORS}° of the "
                            f"360° turn of a LIDAR_TOP sweep: a truncated file?")
    return rows
