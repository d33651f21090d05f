"""A folder of Waymo segments (``*.tfrecord``, or a v2 Parquet root) → one HDF5 per segment: processes,
resume, progress, summary.

Like the AV2 path (:mod:`deltaflow.data.preprocess`): a finished file with the same options is skipped,
each file is written atomically, a bad segment is reported in one line and the others go on.
"""
from __future__ import annotations

import time
from pathlib import Path

from tqdm import tqdm

from deltaflow.data.h5io import is_current_output
from deltaflow.data.index import write_index_files
from deltaflow.data.preprocess import PreprocessSummary, _remove_stale_temps
from deltaflow.data.worker_pool import failure_message, frame_callback, run_jobs
from deltaflow.data.waymo.convert import TFRecordSegment, WaymoOptions, convert_segment
from deltaflow.data.waymo.tfrecord import count_records
from deltaflow.data.waymo.v2 import ParquetSegment, is_v2_root, list_v2_segments


def list_segments(raw_dir: str | Path) -> list:
    """The segments of ``raw_dir``: ``*.tfrecord`` files (v1.4), or a v2 root (``lidar/<context>.parquet`` …),
    or one .tfrecord file."""
    raw_dir = Path(raw_dir)
    if raw_dir.is_file() and raw_dir.suffix == ".tfrecord":
        return [TFRecordSegment(raw_dir)]
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"{raw_dir}: not found (expected a folder of Waymo segment .tfrecord files or a "
                                f"v2 root with lidar/*.parquet)")
    if is_v2_root(raw_dir):
        return list_v2_segments(raw_dir)
    segs = sorted(p for p in raw_dir.glob("*.tfrecord") if not p.name.startswith("."))
    if not segs:
        raise FileNotFoundError(f"{raw_dir}: no *.tfrecord files (Waymo Open v1.4 scene-flow segments) and no "
                                f"v2 lidar/*.parquet")
    return [TFRecordSegment(p) for p in segs]


def _spec(seg) -> tuple:
    """A picklable description of a segment for the worker processes."""
    return ("v2", str(seg.root), seg.name) if isinstance(seg, ParquetSegment) else ("v1", str(seg.path))


def _open(spec: tuple):
    return ParquetSegment(spec[1], spec[2]) if spec[0] == "v2" else TFRecordSegment(spec[1])


def _is_complete(out_path: Path, options: WaymoOptions) -> bool:
    return is_current_output(out_path, options)


def _run_segment(spec: tuple, out_path: str, options_json: str, maps_dir: str | None, compression: str | None,
                 trust_poses: bool = False):
    """(name, frames, points, segments, ground, error or None); never raises for a bad segment."""
    _remove_stale_temps(Path(out_path))
    seg = _open(spec)
    try:
        r = convert_segment(seg, out_path, WaymoOptions.model_validate_json(options_json), maps_dir,
                            on_frame=frame_callback(), compression=compression, trust_poses=trust_poses)
        return seg.name, r.frames, r.points, r.segments, r.ground, None
    except Exception as err:  # reported per segment; the run goes on
        return seg.name, 0, 0, 0, "", failure_message(err, seg.name, seg.where, out_path)


def preprocess_waymo(raw_dir: str | Path, out_dir: str | Path, workers: int = 1, options: WaymoOptions | None = None,
                     maps_dir: str | Path | None = None, overwrite: bool = False, progress: bool = True,
                     compression: str | None = None, trust_poses: bool = False) -> PreprocessSummary:
    """``raw_dir/*.tfrecord`` (or the v2 root's segments) → ``out_dir/<segment>.h5`` and the index pickles.
    ``maps_dir`` (default ``raw_dir/maps`` when present) holds ZeroFlow-layout ground rasters per segment
    (named by the .tfrecord file's stem, or the v2 context name). A segment whose poses do not fit its
    frames fails (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    t0 = time.perf_counter()
    options = options or WaymoOptions()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    segs = list_segments(raw_dir)
    root = Path(raw_dir) if Path(raw_dir).is_dir() else Path(raw_dir).parent
    if maps_dir is None and (root / "maps").is_dir():
        maps_dir = root / "maps"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = PreprocessSummary(logs_total=len(segs))
    todo = []
    for seg in segs:
        out_path = out_dir / f"{seg.name}.h5"
        if not overwrite and _is_complete(out_path, options):
            summary.logs_skipped.append(seg.name)
        else:
            todo.append((_spec(seg), str(out_path)))
    args = (options.model_dump_json(), None if maps_dir is None else str(maps_dir), compression, trust_poses)
    bar = tqdm(total=len(todo), desc="segments", unit="segment", disable=not progress, position=0)
    frame_bar = tqdm(total=sum(count_records(s[1]) for s, _ in todo if s[0] == "v1") or None, desc="frames",
                     unit="frame",
                     disable=not progress, position=1)
    grounds = set()

    def record(res) -> None:
        name, frames, points, segments, ground, err = res
        summary.add_result(name, frames, points, segments, err)
        if err is None:
            grounds.add(ground)
        bar.update(1)

    try:
        run_jobs(_run_segment, [(sp, o, *args) for sp, o in todo], workers, frame_bar, record)
    finally:
        bar.close()
        frame_bar.close()
    summary.index_counts = write_index_files(out_dir)
    summary.seconds = time.perf_counter() - t0
    summary.ground = ", ".join(sorted(grounds))  # type: ignore[attr-defined]
    return summary
