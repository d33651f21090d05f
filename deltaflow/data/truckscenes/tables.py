"""Our reader of a MAN TruckScenes dataroot: nuScenes' schema (``deltaflow.data.nuscenes.tables`` does
the work) with TruckScenes' tables, classes and versions, and its LiDAR ``.pcd`` files.

TruckScenes has no ``log`` or ``map`` table; it adds ``ego_motion_cabin`` and ``ego_motion_chassis``
(the devkit loads them, so they must exist; scene flow uses none of their fields) and an optional
``weather_annotation``. Every LiDAR (LIDAR_LEFT, LIDAR_RIGHT, LIDAR_TOP_FRONT, …) has its own
sample_data chain, calibration and ego poses. tests/data/truckscenes checks this reader against
truckscenes-devkit on simulated dataroots.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deltaflow.data.nuscenes.tables import FIELDS as NUSCENES_FIELDS
from deltaflow.data.nuscenes.tables import NuScenesError, NuScenesTables
from deltaflow.data.truckscenes.categories import av2_category
from deltaflow.data.truckscenes.splits import check_version

LIDARS = ("LIDAR_LEFT", "LIDAR_RIGHT", "LIDAR_TOP_FRONT", "LIDAR_TOP_LEFT", "LIDAR_TOP_RIGHT", "LIDAR_REAR")
PCD_FIELDS = ("x", "y", "z", "intensity")     # what is read; the files also hold a per-point timestamp

FIELDS: dict[str, tuple[str, ...]] = {
    **{name: fields for name, fields in NUSCENES_FIELDS.items() if name not in ("log", "map")},
    "ego_motion_cabin": ("token",),
    "ego_motion_chassis": ("token",),
}


class TruckScenesError(NuScenesError):
    """A TruckScenes dataroot that cannot be used; the message names the file, the record and the field."""


class TruckScenesTables(NuScenesTables):
    """The tables of ``dataroot/version``; ``lidar_sweeps(channel)`` per LiDAR."""

    DATASET = "TruckScenes"
    FIELDS = FIELDS
    error = TruckScenesError
    check_version = staticmethod(check_version)
    av2_category = staticmethod(av2_category)


def read_lidar_pcd(path: str | Path, frame: str = "") -> np.ndarray:
    """(N, 4) float32 rows x, y, z, intensity of a TruckScenes LiDAR ``.pcd`` (sensor frame); ``frame``
    names the frame in messages."""
    from pypcd4 import PointCloud

    path = Path(path)
    if not path.is_file():
        raise TruckScenesError(f"{path}: missing LiDAR point file (named by sample_data.json)")
    try:
        cloud = PointCloud.from_path(path)
    except Exception as err:  # noqa: BLE001 - pypcd4 raises various types for broken headers and bodies
        raise TruckScenesError(f"{path}: not a readable PCD file: {type(err).__name__}: {err}") from None
    missing = [f for f in PCD_FIELDS if f not in cloud.fields]
    if missing:
        raise TruckScenesError(f"{path}: PCD field {missing[0]!r} missing (has {', '.join(cloud.fields)})")
    data = cloud.pc_data
    rows = np.column_stack([np.asarray(data[f], dtype=np.float32) for f in PCD_FIELDS])
    bad = ~np.isfinite(rows[:, :3]).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise TruckScenesError(f"{path}{frame}: {int(bad.sum())} of {len(rows)} points have NaN/Inf in field x, y "
                               f"or z (first: point {first})")
    return rows
