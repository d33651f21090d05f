"""Our reader of a ZOD dataroot's sequence lists: ``trainval-<subset>-<version>.json`` (the split of
every sequence, each entry the sequence's info record) and the paths and times each record names.
Read without the devkit; tests/data/zod checks it against ``zod`` 0.8.0 on simulated dataroots.

An info record names its calibration, ego motion, annotation and sensor files relative to the dataroot,
and each sensor frame's time (ISO 8601, µs). The front camera's frames (``front_blur``, the devkit's
default) give the reference's frame times; the LiDAR frames (``velodyne``) the scans.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

SUBSETS = ("sequences", "drives")
VERSIONS = ("mini", "full")
CAMERA = "front_blur"
LIDAR = "velodyne"
OBJECTS = "object_detection"
INFO_FIELDS = ("id", "start_time", "end_time", "keyframe_time", "calibration_path", "ego_motion_path",
               "metadata_path", "oxts_path", "vehicle_data_path", "annotations", "camera_frames", "lidar_frames",
               "radar_frames")
REQUIRED_INFO_FIELDS = ("id", "keyframe_time", "calibration_path", "ego_motion_path", "camera_frames", "lidar_frames")
FRAME_FIELDS = {LIDAR: ("filepath", "time", "is_compensated"), CAMERA: ("filepath", "time", "height", "width")}
_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


class ZodError(ValueError):
    """A ZOD dataroot that cannot be used; the message names the file, the sequence or frame, and the field."""


def trainval_name(subset: str, version: str) -> str:
    return f"trainval-{subset}-{version}.json"


def time_us(text: Any, where: str) -> int:
    """Microseconds since the epoch of an ISO 8601 time with its zone (ZOD writes ``…T10:50:06.039903Z``)."""
    try:
        t = datetime.fromisoformat(str(text))
    except ValueError:
        raise ZodError(f"{where}: not an ISO 8601 time: {text!r}") from None
    if t.tzinfo is None:
        raise ZodError(f"{where}: time {text!r} has no time zone")
    return (t - _EPOCH) // timedelta(microseconds=1)


@dataclass
class SequenceInfo:
    """One sequence (or drive) as its info record names it (picklable: a worker's whole input)."""

    name: str                    # the sequence id, e.g. "000002"
    split: str
    version: str
    keyframe_us: int
    lidar: list[tuple[Path, int]]     # scan file and its time, in time order
    camera_us: list[int]              # front camera frame times, in time order
    calibration: Path
    ego_motion: Path
    objects: Path | None = None       # the object_detection annotation file, where annotated
    listed_in: str = ""               # the trainval file and entry (messages)

    @property
    def where(self) -> str:
        return f"sequence {self.name}"


def _frames(info: dict, key: str, sensor: str, root: Path, where: str) -> list[tuple[Path, int]]:
    frames = info[key].get(sensor) if isinstance(info[key], dict) else None
    if not frames:
        raise ZodError(f"{where}: field '{key}.{sensor}' missing or empty (has {', '.join(info[key]) or 'none'})"
                       if isinstance(info[key], dict) else f"{where}: field '{key}' is not a mapping")
    out = []
    for j, frame in enumerate(frames):
        unknown = [k for k in frame if k not in FRAME_FIELDS[sensor]]
        if unknown:
            raise ZodError(f"{where}: {key}.{sensor}[{j}]: unknown field {unknown[0]!r} "
                           f"(known: {', '.join(FRAME_FIELDS[sensor])})")
        for k in ("filepath", "time"):
            if k not in frame:
                raise ZodError(f"{where}: {key}.{sensor}[{j}]: field {k!r} missing")
        out.append((root / frame["filepath"], time_us(frame["time"], f"{where}: {key}.{sensor}[{j}].time")))
    if any(b[1] <= a[1] for a, b in zip(out, out[1:])):
        raise ZodError(f"{where}: {key}.{sensor}: frame times not strictly increasing")
    return out


def parse_info(info: Any, root: Path, split: str, version: str, where: str) -> SequenceInfo:
    """A ``SequenceInfo`` of one info record; unknown or missing fields are errors naming them."""
    if not isinstance(info, dict):
        raise ZodError(f"{where}: an info record must be a JSON object, got {type(info).__name__}")
    unknown = [k for k in info if k not in INFO_FIELDS]
    if unknown:
        raise ZodError(f"{where}: unknown field {unknown[0]!r} (known: {', '.join(INFO_FIELDS)})")
    missing = [k for k in REQUIRED_INFO_FIELDS if k not in info]
    if missing:
        raise ZodError(f"{where}: field {missing[0]!r} missing")
    name = str(info["id"])
    where = f"{where} (sequence {name})"
    annotations = info.get("annotations") or {}
    objects = annotations.get(OBJECTS)
    return SequenceInfo(name=name, split=split, version=version,
                        keyframe_us=time_us(info["keyframe_time"], f"{where}: keyframe_time"),
                        lidar=_frames(info, "lidar_frames", LIDAR, root, where),
                        camera_us=[t for _, t in _frames(info, "camera_frames", CAMERA, root, where)],
                        calibration=root / info["calibration_path"], ego_motion=root / info["ego_motion_path"],
                        objects=None if objects is None else root / objects["filepath"], listed_in=where)


def read_json(path: Path, what: str) -> Any:
    """A JSON file; missing or truncated is one line naming it."""
    if not path.is_file():
        raise ZodError(f"{path}: missing {what}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ZodError(f"{path}: not readable JSON ({what}; truncated?): {err}") from None


def read_trainval(root: str | Path, subset: str, version: str) -> tuple[dict[str, list[SequenceInfo]], list[str]]:
    """The sequences of each split (``train``, ``val``) of the dataroot's trainval file, and the ids it
    lists under no split (e.g. ``blacklisted``: the devkit skips them too)."""
    if subset not in SUBSETS:
        raise ZodError(f"subset must be one of {', '.join(SUBSETS)}, got {subset!r}")
    if version not in VERSIONS:
        raise ZodError(f"--version must be one of {', '.join(VERSIONS)}, got {version!r}")
    root = Path(root)
    path = root / trainval_name(subset, version)
    listing = read_json(path, f"sequence list (a ZOD {subset} dataroot of version {version} has it)")
    if not isinstance(listing, dict) or not {"train", "val"} <= set(listing):
        has = ", ".join(listing) if isinstance(listing, dict) else "no JSON object"
        raise ZodError(f"{path}: field 'train' or 'val' missing (has {has})")
    splits, unlisted = {}, []
    for key, entries in listing.items():
        if key not in ("train", "val"):
            unlisted += [str(e.get("id", "?")) if isinstance(e, dict) else "?" for e in entries]
            continue
        splits[key] = [parse_info(e, root, key, version, f"{path}: {key}[{j}]") for j, e in enumerate(entries)]
    names = [s.name for ss in splits.values() for s in ss]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ZodError(f"{path}: sequence {twice[0]} listed more than once")
    return splits, unlisted
