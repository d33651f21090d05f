"""The Waymo Open v2 layout: one Parquet file per component and segment, ``ROOT/<tag>/<context>.parquet``.

Column names and Arrow types are those of the official v2 component classes (``waymo_open_dataset.v2``:
``key.segment_context_name``, ``key.frame_timestamp_micros``, ``key.laser_name``,
``[LiDARComponent].range_image_return1.values`` / ``.shape``, …). Read here: ``lidar``,
``lidar_pose``, ``lidar_calibration``, ``vehicle_pose``, ``lidar_box`` and the scene flow
(``[LiDARFlowComponent]`` columns). The official package defines that component but gives it no
folder tag, so the flow table is found by its columns in any component folder (the simulator writes
it to ``lidar_flow/``). The TOP LiDAR's first return goes through the same geometry and labels as
the v1 records (:func:`deltaflow.data.waymo.frame.frame_from_arrays`). Each component file is read
whole (a 200-frame segment's lidar table is ~0.5 GB in memory).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from deltaflow.data.waymo import proto
from deltaflow.data.waymo.frame import WaymoBox, WaymoFrame, frame_from_arrays, uniform_inclinations
from deltaflow.data.waymo.tfrecord import WaymoDataError

K_SEG, K_TS, K_LASER, K_OBJ = ("key.segment_context_name", "key.frame_timestamp_micros", "key.laser_name",
                               "key.laser_object_id")
LIDAR, POSE, CALIB, VEHICLE, BOX = "LiDARComponent", "LiDARPoseComponent", "LiDARCalibrationComponent", \
    "VehiclePoseComponent", "LiDARBoxComponent"
FLOW = "LiDARFlowComponent"
TAGS = {LIDAR: "lidar", POSE: "lidar_pose", CALIB: "lidar_calibration", VEHICLE: "vehicle_pose", BOX: "lidar_box",
        FLOW: "lidar_flow"}   # lidar_flow: ours (the official package has no tag for the flow component)

_VALUES = pa.list_(pa.float32())
_SHAPE = pa.list_(pa.int32(), 3)
_T16 = pa.list_(pa.float64(), 16)
_KEY_TYPES = {K_SEG: pa.string(), K_TS: pa.int64(), K_LASER: pa.int8(), K_OBJ: pa.string()}


def image_columns(component: str, ret: int = 1) -> tuple[str, str]:
    return f"[{component}].range_image_return{ret}.values", f"[{component}].range_image_return{ret}.shape"


def schema(component: str) -> pa.Schema:
    """The columns we read and write of a component (names and types of the official schema)."""
    keys = {LIDAR: (K_SEG, K_TS, K_LASER), POSE: (K_SEG, K_TS, K_LASER), FLOW: (K_SEG, K_TS, K_LASER),
            CALIB: (K_SEG, K_LASER), VEHICLE: (K_SEG, K_TS), BOX: (K_SEG, K_TS, K_OBJ)}[component]
    fields = [(k, _KEY_TYPES[k]) for k in keys]
    if component in (LIDAR, POSE, FLOW):
        v, s = image_columns(component)
        fields += [(v, _VALUES), (s, _SHAPE)]
    elif component == CALIB:
        fields += [(f"[{CALIB}].extrinsic.transform", _T16), (f"[{CALIB}].beam_inclination.min", pa.float64()),
                   (f"[{CALIB}].beam_inclination.max", pa.float64()),
                   (f"[{CALIB}].beam_inclination.values", pa.list_(pa.float64()))]
    elif component == VEHICLE:
        fields += [(f"[{VEHICLE}].world_from_vehicle.transform", _T16)]
    else:
        fields += [(f"[{BOX}].box.center.{a}", pa.float64()) for a in "xyz"]
        fields += [(f"[{BOX}].box.size.{a}", pa.float64()) for a in "xyz"]
        fields += [(f"[{BOX}].box.heading", pa.float64()), (f"[{BOX}].type", pa.int8()),
                   (f"[{BOX}].num_lidar_points_in_box", pa.int64()), (f"[{BOX}].num_top_lidar_points_in_box", pa.int64())]
        fields += [(f"[{BOX}].speed.{a}", pa.float64()) for a in "xyz"]
    return pa.schema(fields)


def is_v2_root(path: Path) -> bool:
    return (Path(path) / TAGS[LIDAR]).is_dir() and any((Path(path) / TAGS[LIDAR]).glob("*.parquet"))


def list_v2_segments(root: str | Path) -> list["ParquetSegment"]:
    root = Path(root)
    return [ParquetSegment(root, p.stem) for p in sorted((root / TAGS[LIDAR]).glob("*.parquet"))
            if not p.name.startswith(".")]


class ParquetSegment:
    """One segment of a v2 root (the counterpart of ``convert.TFRecordSegment``)."""

    layout = "v2"

    def __init__(self, root: str | Path, context: str):
        self.root, self.name = Path(root), context
        self.where = f"{self.root} (v2 segment {context})"

    def _path(self, component: str) -> Path:
        if component == FLOW:
            for folder in [self.root / TAGS[FLOW], *sorted(p for p in self.root.iterdir() if p.is_dir())]:
                f = folder / f"{self.name}.parquet"
                if f.is_file() and image_columns(FLOW)[0] in pq.read_schema(f).names:
                    return f
            raise WaymoDataError(f"{self.where}: no [{FLOW}] columns in any component folder: the flow labels are "
                                 f"missing (waymo-open-dataset's v2 defines the component but publishes no folder for "
                                 f"it; read the v1.4 scene-flow TFRecords instead)")
        f = self.root / TAGS[component] / f"{self.name}.parquet"
        if not f.is_file():
            raise WaymoDataError(f"{self.where}: component file {f} missing ({component})")
        return f

    def _table(self, component: str) -> pa.Table:
        path = self._path(component)
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as err:
            raise WaymoDataError(f"{path}: unreadable Parquet file: {err}") from None
        for f in schema(component):
            if f.name not in table.column_names:
                if f.name.endswith("num_lidar_points_in_box") or ".speed." in f.name:
                    continue                                  # not needed
                raise WaymoDataError(f"{path}: column {f.name!r} missing ({component})")
        if K_LASER in table.column_names:
            table = table.filter(pc.equal(table[K_LASER], proto.LASER_TOP))
        return table

    def stamps(self) -> tuple[str, list[int]]:
        t = self._table(LIDAR)
        stamps = sorted(int(x) for x in t[K_TS].to_pylist())
        if len(set(stamps)) != len(stamps):
            raise WaymoDataError(f"{self._path(LIDAR)}: two TOP rows for one {K_TS}")
        if not stamps:
            raise WaymoDataError(f"{self._path(LIDAR)}: no TOP LiDAR rows")
        return self.name, stamps

    def frame_where(self, i: int) -> str:
        return f"{self.where}: frame {i}"

    def frames(self, stamps: list[int]) -> Iterator[WaymoFrame]:
        images = {c: _Images(self._table(c), c, self._path(c)) for c in (LIDAR, POSE, FLOW)}
        vehicle = self._table(VEHICLE)
        poses = dict(zip((int(t) for t in vehicle[K_TS].to_pylist()),
                         vehicle[f"[{VEHICLE}].world_from_vehicle.transform"].to_pylist()))
        calib = self._table(CALIB).to_pylist()
        if not calib:
            raise WaymoDataError(f"{self._path(CALIB)}: no TOP calibration row")
        c = calib[0]
        extrinsic = np.asarray(c[f"[{CALIB}].extrinsic.transform"], dtype=np.float64).reshape(4, 4)
        boxes = _boxes_by_timestamp(self._table(BOX))
        for i, ts in enumerate(stamps):
            where = f"{self.where}: frame {i} ({K_TS} {ts})"
            if ts not in poses:
                raise WaymoDataError(f"{where}: no {VEHICLE} row ({self._path(VEHICLE)})")
            image = images[LIDAR].get(ts, where)
            incl = c[f"[{CALIB}].beam_inclination.values"]
            incl = (np.asarray(incl, dtype=np.float64) if incl else
                    uniform_inclinations(c[f"[{CALIB}].beam_inclination.min"], c[f"[{CALIB}].beam_inclination.max"],
                                         image.shape[0]))
            pose = np.asarray(poses[ts], dtype=np.float64).reshape(4, 4)
            yield frame_from_arrays(where, self.name, ts, pose, image, incl, extrinsic, images[POSE].get(ts, where),
                                    images[FLOW].get(ts, where), boxes.get(ts, []))


class _Images:
    """The range images of one component table, by timestamp, without Python lists of their values."""

    def __init__(self, table: pa.Table, component: str, path: Path):
        v, s = image_columns(component)
        self.component, self.path = component, path
        self.row = {int(t): i for i, t in enumerate(table[K_TS].to_pylist())}
        lists = table[v].combine_chunks()
        self.offsets = lists.offsets.to_numpy()
        self.values = lists.values.to_numpy(zero_copy_only=False)
        self.shapes = table[s].to_pylist()

    def get(self, ts: int, where: str) -> np.ndarray:
        if ts not in self.row:
            raise WaymoDataError(f"{where}: no {self.component} row ({self.path})")
        i = self.row[ts]
        values, shape = self.values[self.offsets[i]:self.offsets[i + 1]], [int(d) for d in self.shapes[i]]
        if len(shape) != 3 or int(np.prod(shape)) != values.size:
            raise WaymoDataError(f"{where}: {self.component} shape {shape} does not fit {values.size} values "
                                 f"({self.path})")
        return values.astype(np.float32, copy=False).reshape(shape)


def _boxes_by_timestamp(table: pa.Table) -> dict[int, list[WaymoBox]]:
    out: dict[int, list[WaymoBox]] = {}
    b = f"[{BOX}]"
    for r in table.to_pylist():
        out.setdefault(int(r[K_TS]), []).append(WaymoBox(
            r[K_OBJ], int(r[f"{b}.type"]), np.array([r[f"{b}.box.center.{a}"] for a in "xyz"]),
            np.array([r[f"{b}.box.size.{a}"] for a in "xyz"]), float(r[f"{b}.box.heading"])))
    return out
