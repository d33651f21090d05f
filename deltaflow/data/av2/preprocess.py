"""Raw AV2 logs → one HDF5 file per log, through the one driver (:mod:`deltaflow.data.ingest.driver`:
shards, resume, worker pool, summary).

* A finished log is skipped after a check (file opens, ``complete``, same schema version, GT options,
  eval-mask setting and sweep count); anything else is rewritten.
* A bad log (missing file or column, empty sweep, unreadable map, single sweep, conflicting pose
  rows, a sweep without a pose, duplicated or too-close sweeps, implausible points…) is reported with
  its one-line error and the other logs are still processed.
* A log with gaps in its sweeps (dropped sweeps) is split into segments (see
  :mod:`deltaflow.data.checks`); the summary counts the logs split and their segments.
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.data import schema
from deltaflow.data.av2.convert import NOMINAL_FRAME_RATE_HZ, convert_log
from deltaflow.data.av2.flow import GTOptions
from deltaflow.data.h5io import is_current_output
from deltaflow.data.ingest.driver import LogJob, PreprocessSummary, check_shard, run_logs
from deltaflow.data.ingest.writer import LogResult


def list_raw_logs(raw_dir: str | Path) -> list[Path]:
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"{raw_dir}: raw folder not found (expected a folder of AV2 log folders, e.g. .../sensor/val)")
    logs = sorted(p for p in raw_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not logs:
        raise FileNotFoundError(f"{raw_dir}: no log folders")
    if all(not (p / "sensors").is_dir() for p in logs):
        raise FileNotFoundError(f"{raw_dir}: no folder with sensors/lidar inside; pass the split folder (e.g. .../sensor/val)")
    return logs


def _num_sweeps(raw_log: Path) -> int:
    return len(list((raw_log / "sensors" / "lidar").glob("*.feather")))


def is_complete(out_path: Path, raw_log: Path, options: GTOptions, with_eval_mask: bool) -> bool:
    """True when ``out_path`` is a finished file of this log with the same settings."""
    num_sweeps = _num_sweeps(raw_log)

    def same_log(r) -> bool:
        r.segment_starts  # a file whose segments do not fit it is redone (raises)
        return (bool(r.attrs.get(schema.ATTR_HAS_EVAL_MASK, False)) == with_eval_mask
                and num_sweeps == len(r.timestamps))
    return is_current_output(out_path, options, num_sweeps, check=same_log)


def _convert(spec: tuple, out_path: str, on_frame) -> LogResult:
    log_dir, options_json, eval_masks_dir, frame_rate_hz, compression, trust_poses = spec
    return convert_log(log_dir, out_path, GTOptions.model_validate_json(options_json), eval_masks_dir, frame_rate_hz,
                       on_frame=on_frame, compression=compression, trust_poses=trust_poses)


def preprocess_av2(
    raw_dir: str | Path,
    out_dir: str | Path,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    options: GTOptions | None = None,
    eval_masks_dir: str | Path | None = None,
    frame_rate_hz: float = NOMINAL_FRAME_RATE_HZ,
    overwrite: bool = False,
    progress: bool = True,
    compression: str | None = None,
    write_index: bool = True,
    trust_poses: bool = False,
) -> PreprocessSummary:
    """Preprocess a folder of AV2 log folders into ``out_dir/<log_id>.h5``; returns a summary.

    ``options.allow_missing_annotations`` turns a missing annotations.feather into "no objects"
    (all points static, valid); by default such a log fails with an error naming the file. Poses that do
    not fit the sweeps fail their log (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``.
    """
    options = options or GTOptions()
    check_shard(shard)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not frame_rate_hz > 0:
        raise ValueError(f"frame rate must be > 0 Hz, got {frame_rate_hz}")
    out_dir = Path(out_dir)
    logs = list_raw_logs(raw_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    masks = None if eval_masks_dir is None else str(eval_masks_dir)
    args = (options.model_dump_json(), masks, frame_rate_hz, compression, trust_poses)
    jobs = [LogJob(d.name, out_dir / f"{d.name}.h5", (str(d), *args), f"log {d.name} ({d})",
                   lambda d=d: _num_sweeps(d))
            for d in logs]
    return run_logs(_convert, jobs, workers=workers, shard=shard, overwrite=overwrite, progress=progress,
                    is_complete=lambda j: is_complete(j.out, Path(j.spec[0]), options, masks is not None),
                    index_dirs={"": out_dir} if write_index else None)
