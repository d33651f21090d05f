"""HDF5 per log: the writer (atomic temp file + rename, ``complete`` attribute) and the reader.

Layout (SPEC §5, names in :mod:`deltaflow.data.schema`): one file per log, one group per timestamp
(decimal string), datasets per frame. Our files carry attributes (schema version, coordinate frame,
units, frame rate, source, GT options, ``complete``; from schema 2 ``segment_starts``, the frames where
a log split by gaps in its sweeps starts a new segment). Files written by the reference have none; the
reader opens them too (``is_reference_layout``) and, since their AV2 points are in the up-LiDAR frame
while poses are ego poses, it warns unless the caller passes ``ego_SE3_lidar`` to convert them.

Predictions or other derived arrays are added to an existing file with :func:`add_datasets`, which
copies the file to a temporary one, writes there and renames it over the original, so a reader never
sees a half-updated file (the cost is one file copy per call: batch all frames of a log in one call).
"""
from __future__ import annotations

import json
import logging
import shutil
import warnings
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

from deltaflow.atomic_write import (
    OutputError, atomic_path, commit, describe_os_error, discard, prepare_parent, temp_path_for)
from deltaflow.data import schema

log = logging.getLogger(__name__)

DEFAULT_FRAME_INTERVAL_S = 0.1  # reference files carry no frame rate; AV2/Waymo are 10 Hz


class H5FormatError(ValueError):
    """A file that is not a readable, complete deltaflow/reference log file."""


def segment_starts_attr(keys: Iterable[int | str]) -> np.ndarray:
    """The value of ``schema.ATTR_SEGMENT_STARTS`` for segments whose first frames have these keys."""
    return np.array([str(k) for k in keys], dtype=h5py.string_dtype())


class LogWriter:
    """Write one log file atomically::

        with LogWriter(out_dir / f"{log_id}.h5", attrs) as w:
            w.add_frame(ts, {schema.LIDAR: points, ...})

    Data goes to a hidden temp file; on a clean exit the ``complete`` attribute is set, the file is
    flushed, fsync'ed and renamed onto ``path``. On an exception the temp file is deleted, and a
    killed process leaves only a hidden ``.<name>.tmp-<pid>`` file that never looks complete
    (deltaflow/atomic_write.py names, commits and words every output's failures).
    """

    def __init__(self, path: str | Path, attrs: Mapping[str, Any], compression: str | None = None):
        self.path = Path(path)
        self.tmp = temp_path_for(self.path)
        self.attrs = dict(attrs)
        self.compression = compression
        self._h5: h5py.File | None = None

    def __enter__(self) -> "LogWriter":
        prepare_parent(self.path)
        try:
            self._h5 = h5py.File(self.tmp, "w", track_order=False)
        except OSError as err:
            raise OutputError(describe_os_error(err, self.path)) from None
        for k, v in self.attrs.items():
            self._h5.attrs[k] = v
        self._h5.attrs[schema.ATTR_COMPLETE] = False
        return self

    def add_frame(self, timestamp: int | str, arrays: Mapping[str, np.ndarray]) -> None:
        assert self._h5 is not None, "use LogWriter as a context manager"
        key = str(timestamp)
        if key in self._h5:
            raise H5FormatError(f"{self.path}: frame {key} written twice")
        group = self._h5.create_group(key)
        for name, arr in arrays.items():
            arr = np.asarray(arr)
            kw = {"compression": self.compression} if (self.compression and arr.ndim and arr.size > 1024) else {}
            group.create_dataset(name, data=arr, **kw)

    def attrs_update(self, attrs: Mapping[str, Any]) -> None:
        """Set file attributes known only once the frames are written (e.g. a check run on them)."""
        assert self._h5 is not None, "use LogWriter as a context manager"
        for k, v in attrs.items():
            self._h5.attrs[k] = v

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self._h5 is not None
        try:
            try:
                if exc_type is None:
                    self._h5.attrs[schema.ATTR_COMPLETE] = True
                    self._h5.flush()
                self._h5.close()
            except OSError as err:   # HDF5 reports a full disk on flush/close
                raise OutputError(describe_os_error(err, self.path)) from None
            if exc_type is None:
                commit(self.tmp, self.path)
        finally:
            discard(self.tmp)


def add_datasets(path: str | Path, frames: Mapping[int | str, Mapping[str, np.ndarray]],
                 overwrite: bool = False, attrs: Mapping[str, Any] | None = None) -> None:
    """Add datasets (e.g. ``deltaflow_pred``) to groups of an existing complete file, atomically;
    ``attrs`` are set on the file in the same rewrite."""
    path = Path(path)
    with open_log(path, warn_reference_frame=False) as reader:  # validates: complete, readable
        missing = [str(ts) for ts in frames if str(ts) not in reader.group_keys]
    if missing:
        raise H5FormatError(f"{path}: no frame(s) {', '.join(missing[:5])} to add datasets to")
    with atomic_path(path) as tmp:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as h5:
            for ts, arrays in frames.items():
                group = h5[str(ts)]
                for name, arr in arrays.items():
                    if name in group:
                        if not overwrite:
                            raise H5FormatError(f"{path}: frame {ts} already has dataset {name!r} (pass overwrite=True)")
                        del group[name]
                    group.create_dataset(name, data=np.asarray(arr))
            for key, value in (attrs or {}).items():
                h5.attrs[key] = value


class LogReader:
    """Per-timestamp arrays of one log file, by schema name. Timestamps are sorted numerically."""

    def __init__(self, path: str | Path, ego_SE3_lidar: np.ndarray | None = None, warn_reference_frame: bool = True):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such HDF5 log file")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as err:
            raise H5FormatError(f"{self.path}: not a readable HDF5 file (corrupt or truncated?): {err}") from None
        self.attrs: dict[str, Any] = {k: self._h5.attrs[k] for k in self._h5.attrs}
        self.is_reference_layout = schema.ATTR_SCHEMA_VERSION not in self.attrs
        if not self.is_reference_layout:
            version = int(self.attrs[schema.ATTR_SCHEMA_VERSION])
            if version > schema.SCHEMA_VERSION:
                self.close()
                raise H5FormatError(f"{self.path}: schema version {version} is newer than this deltaflow ({schema.SCHEMA_VERSION})")
            if not bool(self.attrs.get(schema.ATTR_COMPLETE, False)):
                self.close()
                raise H5FormatError(f"{self.path}: file is incomplete (an interrupted write); delete it and preprocess again")
        try:
            keys = list(self._h5.keys())
            self.group_keys: list[str] = sorted(keys, key=_numeric_key)
        except Exception as err:
            self.close()
            raise H5FormatError(f"{self.path}: cannot list frames (corrupt file?): {err}") from None
        self.ego_SE3_lidar = None if ego_SE3_lidar is None else np.asarray(ego_SE3_lidar, dtype=np.float64)
        if self.is_reference_layout and self.ego_SE3_lidar is None and warn_reference_frame:
            msg = (f"{self.path}: reference-layout file (no deltaflow attributes): its AV2 points are in the "
                   f"up-LiDAR frame while its poses are ego poses; pass ego_SE3_lidar (the log's "
                   f"calibration for up_lidar) to convert them to the ego frame. Points are returned as stored.")
            warnings.warn(msg, stacklevel=2)
            log.warning(msg)

    # --- context manager --------------------------------------------------------------------
    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "_h5", None) is not None:
            self._h5.close()
            self._h5 = None

    # --- metadata -----------------------------------------------------------------------------
    @property
    def log_id(self) -> str:
        return self.path.stem

    @property
    def timestamps(self) -> list[int]:
        return [int(k) for k in self.group_keys]

    @property
    def frame_interval_s(self) -> float:
        if schema.ATTR_FRAME_RATE in self.attrs:
            return 1.0 / float(self.attrs[schema.ATTR_FRAME_RATE])
        return DEFAULT_FRAME_INTERVAL_S

    @property
    def segment_starts(self) -> list[int]:
        """Positions (in ``timestamps`` order) of each segment's first frame: a gap in the sweeps
        starts a new segment. Files without the attribute (schema 1, reference files) are one segment."""
        if not self.group_keys:
            return [0]
        raw = self.attrs.get(schema.ATTR_SEGMENT_STARTS)
        if raw is None:
            return [0]
        position = {k: i for i, k in enumerate(self.group_keys)}
        keys = [k.decode() if isinstance(k, bytes) else str(k) for k in np.atleast_1d(raw)]
        starts = [position.get(k) for k in keys]
        if None in starts or not starts or starts[0] != 0 or starts != sorted(set(starts)):
            raise H5FormatError(f"{self.path}: attribute {schema.ATTR_SEGMENT_STARTS!r} = {keys} does not list "
                                f"increasing frames of this file starting with its first frame {self.group_keys[0]}")
        return starts

    @property
    def gt_options(self) -> dict[str, Any] | None:
        raw = self.attrs.get(schema.ATTR_GT_OPTIONS)
        return None if raw is None else json.loads(raw)

    def datasets(self, timestamp: int | str) -> list[str]:
        """Names of every dataset of a frame (schema names and any extra, e.g. predictions)."""
        return sorted(self._group(timestamp).keys())

    def has(self, timestamp: int | str, name: str) -> bool:
        return name in self._group(timestamp)

    # --- data ---------------------------------------------------------------------------------
    def read(self, timestamp: int | str, name: str) -> np.ndarray:
        group = self._group(timestamp)
        if name not in group:
            raise KeyError(f"{self.path}: frame {timestamp} has no dataset {name!r} (has {', '.join(sorted(group))})")
        try:
            arr = group[name][()]
        except Exception as err:
            raise H5FormatError(f"{self.path}: frame {timestamp}, dataset {name!r} unreadable (corrupt file?): {err}") from None
        return self._to_ego(name, arr)

    def read_frame(self, timestamp: int | str, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        names = self.datasets(timestamp) if names is None else list(names)
        return {n: self.read(timestamp, n) for n in names}

    def _group(self, timestamp: int | str) -> h5py.Group:
        if self._h5 is None:
            raise H5FormatError(f"{self.path}: reader is closed")
        key = str(timestamp)
        if key not in self._h5:
            raise KeyError(f"{self.path}: no frame {key}")
        return self._h5[key]

    def _to_ego(self, name: str, arr: np.ndarray) -> np.ndarray:
        if self.ego_SE3_lidar is None or not self.is_reference_layout:
            return arr
        T = self.ego_SE3_lidar
        if name == schema.LIDAR:
            return (arr.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(arr.dtype)
        if name == schema.FLOW:  # a displacement: rotate only
            return (arr.astype(np.float64) @ T[:3, :3].T).astype(arr.dtype)
        return arr


def open_log(path: str | Path, **kwargs) -> LogReader:
    return LogReader(path, **kwargs)


def is_current_output(out_path: str | Path, options, source_num_sweeps: int | None = None, check=None) -> bool:
    """True when ``out_path`` is a finished deltaflow file of this schema version, written with ``options``
    (the pydantic model stored in ``gt_options``) from a source of ``source_num_sweeps`` sweeps (None: as
    many as the file holds) and ``check(reader)`` holds: the preprocessing drivers' resume test."""
    out_path = Path(out_path)
    if not out_path.is_file():
        return False
    try:
        with open_log(out_path, warn_reference_frame=False) as r:
            a = r.attrs
            if r.is_reference_layout or int(a[schema.ATTR_SCHEMA_VERSION]) != schema.SCHEMA_VERSION:
                return False
            stored = a[schema.ATTR_GT_OPTIONS]
            # a file from before an option existed names fewer keys: its defaults may not be what wrote it
            if type(options).model_validate_json(stored) != options or set(json.loads(stored)) != set(json.loads(options.model_dump_json())):
                return False
            expected = len(r.timestamps) if source_num_sweeps is None else source_num_sweeps
            if int(a[schema.ATTR_SOURCE_NUM_SWEEPS]) != expected:
                return False
            return check is None or bool(check(r))
    except (H5FormatError, KeyError, ValueError, OSError):
        return False


def _numeric_key(k: str):
    return (0, int(k), k) if k.isdigit() else (1, 0, k)
