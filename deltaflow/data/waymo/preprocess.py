"""A folder of Waymo segments (``*.tfrecord``, or a v2 Parquet root) → one HDF5 per segment: processes,
resume, progress, summary.

Through the one driver (:mod:`deltaflow.data.ingest.driver`): shards, resume (a finished file with the
same options is skipped), atomic files, a bad segment reported in one line while the others go on.
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.data.h5io import is_current_output
from deltaflow.data.ingest.driver import LogJob, PreprocessSummary, check_shard, run_logs
from deltaflow.data.ingest.writer import LogResult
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


def _convert(spec: tuple, out_path: str, on_frame) -> LogResult:
    seg, options_json, maps_dir, compression, trust_poses = spec
    return convert_segment(_open(seg), out_path, WaymoOptions.model_validate_json(options_json), maps_dir,
                           on_frame=on_frame, compression=compression, trust_poses=trust_poses)


def preprocess_waymo(raw_dir: str | Path, out_dir: str | Path, workers: int = 1, options: WaymoOptions | None = None,
                     maps_dir: str | Path | None = None, overwrite: bool = False, progress: bool = True,
                     compression: str | None = None, trust_poses: bool = False,
                     shard: tuple[int, int] = (0, 1)) -> PreprocessSummary:
    """``raw_dir/*.tfrecord`` (or the v2 root's segments) → ``out_dir/<segment>.h5`` and the index pickles.
    ``maps_dir`` (default ``raw_dir/maps`` when present) holds ZeroFlow-layout ground rasters per segment
    (named by the .tfrecord file's stem, or the v2 context name). A segment whose poses do not fit its
    frames fails (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``. The summary's ``ground`` says
    the ground methods used."""
    options = options or WaymoOptions()
    check_shard(shard)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    segs = list_segments(raw_dir)
    root = Path(raw_dir) if Path(raw_dir).is_dir() else Path(raw_dir).parent
    if maps_dir is None and (root / "maps").is_dir():
        maps_dir = root / "maps"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    args = (options.model_dump_json(), None if maps_dir is None else str(maps_dir), compression, trust_poses)
    jobs = [LogJob(seg.name, out_dir / f"{seg.name}.h5", (_spec(seg), *args), seg.where,
                   (lambda p=seg.path: count_records(p)) if isinstance(seg, TFRecordSegment) else None)
            for seg in segs]
    return run_logs(_convert, jobs, workers=workers, shard=shard, overwrite=overwrite, progress=progress,
                    unit="segment", is_complete=lambda j: is_current_output(j.out, options),
                    index_dirs={"": out_dir})
