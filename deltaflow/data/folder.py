"""Custom data: a folder of per-frame point files + a poses file → one HDF5 log (no labels).

Folder layout::

    DIR/
      <frame>.npy | .bin | .ply | .pcd   one file per frame, points in that frame's ego/sensor frame
      poses.txt | poses.npy              world_SE3_ego per frame (or pass --poses FILE)

* Frame order: numeric order of the file stems when every stem is an integer (the stem is then the
  group key, e.g. a timestamp); else, when every stem is one prefix + a number (``scan_7``,
  ``scan_10``), the order of those numbers (not the string order) with keys 0, 1, 2…; else
  lexicographic order with keys 0, 1, 2…. Two files with one number are an error.
* Timing: with numbered files, the numbers are the frame times. A step over 1.5 × the median step
  (dropped frames) splits the log into segments: no pair, ego motion or history window crosses it.
  A step of zero or under half the median is an error (:mod:`deltaflow.data.checks`).
* ``.npy``: (N, ≥3) array, the first 3 columns are x, y, z, or a structured array with fields x, y, z.
  ``.bin``: raw little-endian records of one float type, laid out as ``bin_layout`` says
  (:class:`BinLayout`; default KITTI ``x,y,z,intensity:float32``); the file size must be a whole
  number of records. ``.ply`` (plyfile): ascii or binary, vertex x, y, z. ``.pcd`` (pypcd4): every PCL
  encoding (ascii, binary, binary_compressed), fields x, y, z.
* Points are checked: rows with NaN/Inf are dropped (no-return points of organised clouds) and counted
  in the summary, but a frame with more than 90 % of them is an error; coordinates beyond 5 km or all
  zero are an error. For ``.bin`` files the error says which layout the bytes look like instead, and a
  file whose size fits the layout but whose records do not (5 float32 columns read as 4 when the point
  count is a multiple of 4: every column then holds the same mix of values) is refused too. Not
  recognised: a declared record that is a whole multiple of the file's (4 columns declared as 8).
* Poses: world_SE3_frame of the frame the points are in (the LiDAR's or the ego vehicle's), ``.npy``
  of shape (F, 4, 4), (F, 3, 4) or (F, 12); or text, one line per frame in frame order with 12 (3×4)
  or 16 (4×4) row-major numbers, optionally preceded by the frame stem (then lines are matched by
  stem; identical repeated lines are merged, different ones are an error). Lines starting with # are
  comments. Each must be rigid. KITTI's poses.txt are the left camera's, not the LiDAR's: use
  :mod:`deltaflow.data.kitti`. The poses are checked against the scans
  (:mod:`deltaflow.data.pose_check`): poses that do not fit are an error unless ``trust_poses``.
* Ground: linefit when installed, else a RANSAC plane per frame, or none (:mod:`deltaflow.data.ground`);
  the method asked for is the file's ``gt_options``, the one used per frame its ``ground_method``.
* The shared steps (checks, ground, the poses check, the file) are :mod:`deltaflow.data.ingest`'s.
* Errors are :class:`FolderDataError` (a ValueError), one line naming the file and the frame; a
  failed run leaves no output file (an earlier one at ``out_path`` is removed).
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deltaflow.data.checks import MAX_ABS_COORD_M, MAX_NAN_SHARE, SweepTiming, check_coordinates, sweep_timing
from deltaflow.data.ground import GroundFit, resolve_ground_method
from deltaflow.data.ingest.attrs import FitGroundOptions, LogAttrs
from deltaflow.data.ingest.frames import Frame, LogPlan
from deltaflow.data.ingest.writer import replacing, write_log
from deltaflow.data.odometry import odometry_poses, trajectory_summary
from deltaflow.geometry import check_rigid

logger = logging.getLogger(__name__)

POINT_SUFFIXES = (".npy", ".bin", ".ply", ".pcd")




class FolderDataError(ValueError):
    pass


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split())


# --- .bin record layout ---------------------------------------------------------------------------
_BIN_DTYPES = {"float16": "<f2", "f2": "<f2", "float32": "<f4", "f4": "<f4", "float64": "<f8", "f8": "<f8"}


@dataclass(frozen=True)
class BinLayout:
    """Columns and float type of the records of a ``.bin`` point file."""

    names: tuple[str, ...]
    dtype: np.dtype

    @classmethod
    def parse(cls, text: str) -> "BinLayout":
        cols, _, kind = str(text).strip().partition(":")
        names = tuple(c.strip() for c in cols.split(","))
        where = f"bin layout {text!r}"
        if kind.strip().lower() not in _BIN_DTYPES and kind:
            raise ValueError(f"{where}: unknown type {kind!r} (use float32, float64 or float16)")
        if not all(names) or not {"x", "y", "z"} <= set(names):
            raise ValueError(f"{where}: name the columns, comma-separated, including x, y and z, optionally "
                             f"followed by :float32 (default), :float64 or :float16, e.g. x,y,z,intensity:float32")
        repeated = sorted({n for n in names if n != "_" and names.count(n) > 1})
        if repeated:
            raise ValueError(f"{where}: column(s) {', '.join(repeated)} named twice")
        return cls(names, np.dtype(_BIN_DTYPES[kind.strip().lower() or "float32"]))

    @classmethod
    def coerce(cls, value: "BinLayout | str | int") -> "BinLayout":
        """A layout, its text, or a column count (x, y, z + unused float32 columns, the old ``bin_columns``)."""
        if isinstance(value, BinLayout):
            return value
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if value < 3:
                raise ValueError(f"a .bin record needs at least 3 columns (x, y, z), got {value}")
            return cls(("x", "y", "z", *["_"] * (int(value) - 3)), np.dtype("<f4"))
        return cls.parse(value)

    @property
    def record_bytes(self) -> int:
        return len(self.names) * self.dtype.itemsize

    @property
    def xyz_columns(self) -> list[int]:
        return [self.names.index(c) for c in "xyz"]

    @property
    def type_name(self) -> str:
        return f"float{8 * self.dtype.itemsize}"

    def __str__(self) -> str:
        return f"{','.join(self.names)}:{self.type_name}"

    def describe(self) -> str:
        return f"{len(self.names)} × {self.type_name}"

    def describe_guess(self) -> str:
        return f"{self.type_name} × {len(self.names)} ({self.record_bytes} bytes per point)"


DEFAULT_BIN_LAYOUT = BinLayout.parse("x,y,z,intensity:float32")


# --- point files --------------------------------------------------------------------------------
def read_points(path: str | Path, bin_layout: BinLayout | str | int = DEFAULT_BIN_LAYOUT) -> np.ndarray:
    """(N, 3) float32 x, y, z of one point file, rows with NaN/Inf dropped (see :func:`load_points`)."""
    return load_points(path, bin_layout)[0]


def load_points(path: str | Path, bin_layout: BinLayout | str | int = DEFAULT_BIN_LAYOUT) -> tuple[np.ndarray, int]:
    """(finite x, y, z as float32, number of rows dropped for NaN/Inf), after the checks of the module doc."""
    xyz, finite = load_points_and_rows(path, bin_layout)
    return xyz, int(len(finite) - len(xyz))


def load_points_and_rows(path: str | Path, bin_layout: BinLayout | str | int = DEFAULT_BIN_LAYOUT
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(finite x, y, z as float32, (rows,) bool: which rows of the file were kept), after the checks of the
    module doc: per-point labels stored beside the file (SemanticKITTI) are cut with the same rows."""
    path = Path(path)
    layout = BinLayout.coerce(bin_layout)
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            xyz = _read_npy(path)
        elif suffix == ".bin":
            xyz = _read_bin(path, layout)
        elif suffix == ".ply":
            xyz = _read_ply(path)
        elif suffix == ".pcd":
            xyz = _read_pcd(path)
        else:
            raise FolderDataError(f"{path}: unsupported point file type (use {', '.join(POINT_SUFFIXES)})")
    except FolderDataError:
        raise
    except Exception as err:
        raise FolderDataError(f"{path}: cannot read points: {type(err).__name__}: {_one_line(err)}") from None
    with np.errstate(over="ignore", invalid="ignore"):  # values beyond float32 become Inf: counted below
        xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    if len(xyz) == 0:
        raise FolderDataError(f"{path}: no points")
    # For a .bin file, an error also says which layout its bytes look like (worked out only then).
    hint = (lambda: _bin_hint(path, layout)) if suffix == ".bin" else ""
    finite = np.isfinite(xyz).all(axis=1)
    dropped = int(len(xyz) - finite.sum())
    if dropped > MAX_NAN_SHARE * len(xyz):
        raise FolderDataError(f"{path}: {dropped:,} of {len(xyz):,} points ({dropped / len(xyz):.0%}) have NaN/Inf "
                              f"in x, y or z{hint() if callable(hint) else ': a broken file?'}")
    if dropped:
        xyz = xyz[finite]  # NaN returns (no echo) are common in organised .pcd/.ply clouds
    check_coordinates(xyz, str(path), hint, FolderDataError)
    if suffix == ".bin":
        _check_bin_records(path, layout)
    return xyz, finite


def _read_npy(path: Path) -> np.ndarray:
    arr = np.load(path, allow_pickle=False)
    if arr.dtype.names is not None:
        if not {"x", "y", "z"} <= set(arr.dtype.names):
            raise FolderDataError(f"{path}: structured array lacks field x, y or z (has {', '.join(arr.dtype.names)})")
        return np.stack([arr[c].ravel() for c in "xyz"], axis=1)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise FolderDataError(f"{path}: expected an (N, >=3) array, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise FolderDataError(f"{path}: expected numbers, got dtype {arr.dtype}")
    return arr[:, :3]


def _read_bin(path: Path, layout: BinLayout) -> np.ndarray:
    size = path.stat().st_size
    if size % layout.record_bytes:
        raise FolderDataError(f"{path}: size {size:,} bytes is not a multiple of {layout.record_bytes} "
                              f"({layout.describe()}, layout {layout}){_bin_hint(path, layout)}")
    raw = np.fromfile(path, dtype=layout.dtype)
    return raw.reshape(-1, len(layout.names))[:, layout.xyz_columns]


# Under a wrong record length every column holds the same mix of values (no contrast between columns),
# and consecutive records of scan-ordered points stop being alike (high incoherence). Another layout is
# taken for the file's own only on strong evidence of either.
_CONTRAST_EVIDENCE = 4.0      # another layout's columns differ 4× more…
_MIN_CONTRAST = 0.2           # … and clearly (a fifth of the value range)
_COHERENCE_EVIDENCE = 8.0     # or its consecutive records are 8× more alike
_SAMPLE_BYTES = 1 << 17
_MIN_RECORDS_TO_COMPARE = 1024


@dataclass(frozen=True)
class _LayoutFit:
    dtype: np.dtype
    cols: int
    contrast: float     # spread of the columns' 10/50/90 % quantiles, in units of the 5–95 % value range
    incoherence: float  # median |v[i + cols] − v[i]| / median |v|


def _layout_fit(data: bytes, dtype: np.dtype, cols: int, xyz=(0, 1, 2)) -> _LayoutFit | None:
    """How well ``cols`` columns of ``dtype`` fit the bytes ``data``; None when its points are implausible."""
    n = (len(data) // (cols * dtype.itemsize)) * cols
    with np.errstate(invalid="ignore", over="ignore"):  # garbage bytes hold signalling NaNs and huge values
        v = np.frombuffer(data, dtype=dtype, count=n).astype(np.float64)
        v[~np.isfinite(v)] = np.nan
        table = v.reshape(-1, cols)
        pts = table[:, list(xyz)]
        ok = ~np.isnan(pts).any(axis=1)
        if len(pts) < 2 or ok.mean() < 1 - MAX_NAN_SHARE:
            return None
        absval = np.abs(pts[ok])
        if absval.max() > MAX_ABS_COORD_M or not absval.any():
            return None
        # Without NaN (the file's own layout, mostly) the plain quantiles: the same values, 3× faster.
        quantile, median = (np.nanquantile, np.nanmedian) if np.isnan(v).any() else (np.quantile, np.median)
        q = quantile(table, [0.1, 0.5, 0.9], axis=0)
        lo, hi = quantile(table, [0.05, 0.95])
        diff = np.abs(v[cols:] - v[:-cols])
        scale = median(np.abs(v))
        incoherence = float(median(diff) / scale) if scale > 0 else 0.0
    contrast = float(np.nanmax(np.abs(q - q.mean(axis=1, keepdims=True))) / (hi - lo)) if hi > lo else 0.0
    return _LayoutFit(dtype, cols, contrast, incoherence)


def _layout_candidates(size: int, declared: BinLayout):
    """Layouts of 3 to 8 float32 or float64 columns (other than ``declared``) that fit ``size`` bytes."""
    for type_name in ("float32", "float64"):
        dtype = np.dtype(_BIN_DTYPES[type_name])
        for cols in range(3, 9):
            fits = size > 0 and size % (cols * dtype.itemsize) == 0
            if fits and (dtype, cols) != (declared.dtype, len(declared.names)):
                yield dtype, cols


def _other_fits(data: bytes, size: int, declared: BinLayout) -> list[_LayoutFit]:
    return [fit for dtype, cols in _layout_candidates(size, declared)
            if (fit := _layout_fit(data, dtype, cols)) is not None]


def _likeliest(fits: list[_LayoutFit], declared: BinLayout) -> _LayoutFit:
    """Among the layouts whose columns differ about as much as the best one's (a multiple of the true
    record length does too), the likeliest slip: the declared columns in another type, then one
    column more or fewer (more first), and so on."""
    top = max(f.contrast for f in fits)
    n = len(declared.names)
    close = [f for f in fits if f.contrast >= 0.5 * top]
    return min(close, key=lambda f: (f.cols != n, abs(f.cols - n), -f.cols, f.dtype != declared.dtype))


def _suggest(declared: BinLayout, fit: _LayoutFit) -> BinLayout:
    extra = [n for n in declared.names if n not in ("x", "y", "z")]
    return BinLayout(("x", "y", "z", *(extra + ["_"] * fit.cols)[: fit.cols - 3]), fit.dtype)


def _read_sample(path: Path) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(_SAMPLE_BYTES)


def _bin_hint(path: Path, layout: BinLayout) -> str:
    """'; looks like float64 × 4 (32 bytes per point): pass --bin-layout …' for an error message."""
    fits = _other_fits(_read_sample(path), path.stat().st_size, layout)
    if not fits:
        return ("; no float32 or float64 layout of 3 to 8 columns gives plausible points either "
                "(not a raw point file, or x, y, z not the first columns?)")
    suggestion = _suggest(layout, _likeliest(fits, layout))
    return f"; looks like {suggestion.describe_guess()}: pass --bin-layout {suggestion}"


def _check_bin_records(path: Path, layout: BinLayout) -> None:
    """A file whose size fits the layout can still hold another one (5 float32 columns read as 4, when
    the point count is a multiple of 4)."""
    size = path.stat().st_size
    if layout.dtype.itemsize < 4 or size < _MIN_RECORDS_TO_COMPARE * layout.record_bytes:
        return
    data = _read_sample(path)
    own = _layout_fit(data, layout.dtype, len(layout.names), layout.xyz_columns)
    fits = _other_fits(data, size, layout)
    if own is None or not fits:
        return
    contrast = max(f.contrast for f in fits)
    coherent = min(fits, key=lambda f: f.incoherence)
    if contrast >= max(_MIN_CONTRAST, _CONTRAST_EVIDENCE * own.contrast):
        why = f"its columns hold the same mix of values, unlike those of {_likeliest(fits, layout).cols} columns"
        suggestion = _suggest(layout, _likeliest(fits, layout))
    elif coherent.incoherence * _COHERENCE_EVIDENCE < own.incoherence:
        ratio = own.incoherence / max(coherent.incoherence, 1e-12)
        why = f"consecutive points differ {ratio:.0f}× more than with {coherent.cols} columns"
        suggestion = _suggest(layout, coherent)
    else:
        return
    raise FolderDataError(f"{path}: its records do not look like {layout.describe()} (layout {layout}): {why}; "
                          f"looks like {suggestion.describe_guess()}: pass --bin-layout {suggestion}")


def _read_ply(path: Path) -> np.ndarray:
    """x, y, z of the vertex element of a PLY file (ascii or binary, any property types) via plyfile."""
    from plyfile import PlyData, PlyHeaderParseError

    try:
        ply = PlyData.read(str(path))
    except PlyHeaderParseError as err:
        raise FolderDataError(f"{path}: not a PLY file ({_one_line(err)})") from None
    except (ValueError, EOFError, IndexError) as err:   # a body shorter than its header says
        raise FolderDataError(f"{path}: truncated or malformed PLY ({_one_line(err)})") from None
    if "vertex" not in ply:
        raise FolderDataError(f"{path}: PLY has no vertex element (has {[e.name for e in ply.elements]})")
    vertex = ply["vertex"].data
    names = list(vertex.dtype.names or ())
    if not {"x", "y", "z"} <= set(names):
        raise FolderDataError(f"{path}: PLY vertex element lacks x, y or z (has {names})")
    return np.stack([np.asarray(vertex[c], dtype=np.float64) for c in "xyz"], axis=1)


def _read_pcd(path: Path) -> np.ndarray:
    """x, y, z of a PCD file in every PCL encoding (ascii, binary, binary_compressed) via pypcd4."""
    head = path.read_bytes()[:4096]
    if b"DATA" not in head or b"FIELDS" not in head:
        raise FolderDataError(f"{path}: not a PCD file (no FIELDS or DATA line in its header)")
    from pypcd4 import PointCloud

    try:
        cloud = PointCloud.from_path(path)
    except Exception as err:  # noqa: BLE001 - pypcd4 raises various types for broken headers and bodies
        raise FolderDataError(f"{path}: not a readable PCD file ({type(err).__name__}: {_one_line(err)})") from None
    fields = list(cloud.fields)
    if not {"x", "y", "z"} <= set(fields):
        raise FolderDataError(f"{path}: PCD lacks field x, y or z (has {fields})")
    return np.asarray(cloud.numpy(("x", "y", "z")), dtype=np.float64)


# --- frames and poses ---------------------------------------------------------------------------
_NUMBERED = re.compile(r"^(.*?)(\d+)$")


@dataclass
class FrameFiles:
    """The point files of a folder in frame order; ``numbers`` are their times (None: not numbered)."""

    files: list[Path]
    keys: list[int]
    numbers: list[int] | None


def list_frames(folder: Path) -> FrameFiles:
    files = [p for p in folder.iterdir() if p.suffix.lower() in POINT_SUFFIXES and p.is_file()
             and not p.name.startswith("poses")]
    if not files:
        raise FolderDataError(f"{folder}: no point files ({', '.join(POINT_SUFFIXES)})")
    if all(p.stem.isdigit() for p in files):
        files = _sort_by_number(folder, files, {p: int(p.stem) for p in files})
        keys = [int(p.stem) for p in files]
        return FrameFiles(files, keys, keys)
    match = {p: _NUMBERED.match(p.stem) for p in files}
    if all(match.values()) and len({m.group(1) for m in match.values()}) == 1:
        # scan_7 before scan_10: the string order would put them the other way round.
        files = _sort_by_number(folder, files, {p: int(m.group(2)) for p, m in match.items()})
        return FrameFiles(files, list(range(len(files))), [int(match[p].group(2)) for p in files])
    files.sort(key=lambda p: p.name)
    return FrameFiles(files, list(range(len(files))), None)


def _sort_by_number(folder: Path, files: list[Path], number: dict[Path, int]) -> list[Path]:
    files = sorted(files, key=lambda p: (number[p], p.name))
    for a, b in zip(files, files[1:]):
        if number[a] == number[b]:
            raise FolderDataError(f"{folder}: point files {a.name} and {b.name} have the same frame number {number[a]}")
    return files


def _pose_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of the non-comment lines of a text poses file, all of one length."""
    out = []
    for no, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            out.append((no, re.split(r"[,\s]+", line.strip())))
    for no, tok in out:
        if len(tok) != len(out[0][1]):
            raise FolderDataError(f"{path}: line {no} has {len(tok)} fields, line {out[0][0]} has {len(out[0][1])}")
    return out


def _numbers(path: Path, no: int, tokens: list[str]) -> list[float]:
    try:
        return [float(v) for v in tokens]
    except ValueError:
        raise FolderDataError(f"{path}: line {no}: pose lines hold 12 or 16 numbers, optionally after the frame "
                              f"stem; got {' '.join(tokens)[:80]!r}") from None


def _rows_by_stem(path: Path, lines: list[tuple[int, list[str]]], files: list[Path]) -> list[list[float]]:
    """Lines "<stem> <12 or 16 numbers>" matched to the files; a stem given twice must repeat its pose."""
    by_stem: dict[str, tuple[int, list[float]]] = {}
    for no, tok in lines:
        first = by_stem.setdefault(tok[0], (no, _numbers(path, no, tok[1:])))
        if first[0] != no and first[1] != _numbers(path, no, tok[1:]):
            raise FolderDataError(f"{path}: frame {tok[0]} has two different poses (lines {first[0]} and {no})")
    missing = [p.stem for p in files if p.stem not in by_stem]
    if missing:
        raise FolderDataError(f"{path}: no pose for {len(missing)} frame(s): {', '.join(missing[:5])}"
                              + (" …" if len(missing) > 5 else ""))
    return [by_stem[p.stem][1] for p in files]


def read_poses(path: Path, files: list[Path]) -> np.ndarray:
    n = len(files)
    try:
        if path.suffix == ".npy":
            arr = np.load(path, allow_pickle=False).astype(np.float64)
            rows = arr.reshape(len(arr), -1) if arr.ndim >= 2 else arr
        else:
            lines = _pose_lines(path)
            if not lines:
                raise FolderDataError(f"{path}: no pose lines (only blank lines or # comments)")
            if len(lines[0][1]) in (13, 17):
                values = _rows_by_stem(path, lines, files)
            else:
                values = [_numbers(path, no, tok) for no, tok in lines]
            rows = np.array(values, dtype=np.float64).reshape(len(values), -1)
    except FolderDataError:
        raise
    except Exception as err:
        raise FolderDataError(f"{path}: cannot read poses: {type(err).__name__}: {_one_line(err)}") from None
    if rows.ndim != 2 or rows.shape[1] not in (12, 16):
        raise FolderDataError(f"{path}: poses must be (F, 12), (F, 3, 4) or (F, 4, 4), got {rows.shape}")
    if len(rows) != n:
        raise FolderDataError(f"{path}: {len(rows)} poses for {n} frames (one pose per point file or scan)")
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, : rows.shape[1] // 4] = rows.reshape(n, -1, 4)
    for i, T in enumerate(poses):
        check_rigid(T, f"{path}: pose of frame {files[i].name}")
    return poses


def frame_timing(folder: Path, frames: FrameFiles) -> SweepTiming:
    """Segments of numbered frames (gaps in the numbers split the log); unnumbered frames are one."""
    if frames.numbers is None:
        return SweepTiming(len(frames.files), 1.0, (0,))
    names = [p.name for p in frames.files]
    return sweep_timing(frames.numbers, lambda i: names[i], lambda dt: f"{dt:g}", str(folder), FolderDataError)


def find_poses(folder: Path, poses_path: str | Path | None) -> Path:
    if poses_path is not None:
        if not Path(poses_path).is_file():
            raise FileNotFoundError(f"{poses_path}: poses file not found")
        return Path(poses_path)
    found = [c for c in (folder / "poses.txt", folder / "poses.npy") if c.is_file()]
    if not found:
        raise FolderDataError(f"{folder}: no poses.txt or poses.npy (pass --poses FILE, or --odometry kiss-icp to "
                              f"estimate them from the scans)")
    return found[0]


def preprocess_folder(folder: str | Path, out_path: str | Path, poses_path: str | Path | None = None,
                      frame_rate_hz: float = 10.0, ground: str = "auto", ground_threshold_m: float = 0.3,
                      bin_layout: BinLayout | str | int = DEFAULT_BIN_LAYOUT, progress: bool = True,
                      seed: int = 0, odometry: str | None = None, odometry_max_range_m: float = 100.0,
                      trust_poses: bool = False) -> dict:
    """Write ``out_path`` (one HDF5 log, deltaflow layout without flow labels); returns a summary dict
    (frames, points, segments, NaN/Inf points dropped, seconds, out, pose_check; with ``odometry="kiss-icp"``
    the poses come from LiDAR odometry and ``odometry`` holds its trajectory summary). Bad input raises
    FolderDataError and leaves no file at ``out_path`` (see the module doc); so do poses that do not fit
    the scans (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    folder, out_path = Path(folder), Path(out_path)
    if odometry not in (None, "kiss-icp"):
        raise ValueError(f"odometry must be 'kiss-icp' or none, got {odometry!r}")
    if odometry is not None and poses_path is not None:
        raise ValueError(f"give either a poses file ({poses_path}) or --odometry {odometry}, not both")
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a folder")
    ground = resolve_ground_method(ground)
    if not frame_rate_hz > 0:
        raise ValueError(f"frame rate must be > 0 Hz, got {frame_rate_hz}")
    if not ground_threshold_m > 0:
        raise ValueError(f"ground threshold must be > 0 m, got {ground_threshold_m}")
    layout = BinLayout.coerce(bin_layout)
    with replacing(out_path):
        plan, trajectory, nan_frames = _plan(folder, poses_path, frame_rate_hz, GroundFit(ground, ground_threshold_m, seed),
                                             layout, progress, odometry, odometry_max_range_m)
        result = write_log(plan, out_path, trust_poses=trust_poses, progress=progress)
    if result.nan_points_dropped:
        logger.warning("%s: dropped %d points with NaN/Inf coordinates in %d of %d frames", folder,
                       result.nan_points_dropped, len(nan_frames), result.frames)
    return result.summary(odometry=trajectory)


def _plan(folder: Path, poses_path, frame_rate_hz: float, ground: GroundFit, layout: BinLayout, progress: bool,
          odometry: str | None, odometry_max_range_m: float) -> tuple[LogPlan, dict | None, set[int]]:
    """The folder's log (its poses read or estimated), the odometry's trajectory summary, and the set the
    write pass fills with the frames that had NaN/Inf rows."""
    frames = list_frames(folder)
    files, keys = frames.files, frames.keys
    if len(files) < 2:
        raise FolderDataError(f"{folder}: a single frame ({files[0].name}) gives no flow pair; a log needs at "
                              f"least two frames")
    timing = frame_timing(folder, frames)
    trajectory = None
    if odometry is None:
        poses = read_poses(find_poses(folder, poses_path), files)
        pose_source = "poses file"
    else:   # a first pass over the scans (points are read again when written: memory stays one scan)
        scans = (load_points(p, layout)[0] for p in tqdm(files, desc="odometry", disable=not progress))
        poses = odometry_poses(scans, odometry_max_range_m, str(folder))
        trajectory = trajectory_summary(poses)
        pose_source = f"kiss-icp (max range {odometry_max_range_m:g} m)"
    nan_frames: set[int] = set()

    def read():
        for i, path in enumerate(files):
            pts, dropped = load_points(path, layout)
            if dropped:
                nan_frames.add(i)
            yield Frame(pts, poses[i], dropped=dropped)

    attrs = LogAttrs(source=f"folder:{folder.name}", source_num_sweeps=len(files), frame_rate_hz=float(frame_rate_hz),
                     record_interval=False, pose_source=pose_source,
                     gt_options=FitGroundOptions(ground=ground.method,
                                                 ground_threshold_m=ground.threshold_m).model_dump_json())
    plan = LogPlan(where=str(folder), error=FolderDataError, stamps=frames.numbers or list(range(len(files))),
                   keys=keys, names=[p.name for p in files], time_unit="number", attrs=attrs, frames=read,
                   ground=ground, check_points=lambda i: load_points(files[i], layout)[0], poses=poses, timing=timing)
    return plan, trajectory, nan_frames
