"""Raw AV2 logs → one HDF5 file per log: process pool, shards, resume, progress, summary.

* ``shard=(i, n)`` takes every n-th log (sorted by id) starting at i, for cluster array jobs.
* A finished log is skipped after a check (file opens, ``complete``, same schema version, GT options,
  eval-mask setting and sweep count); anything else is rewritten.
* Each log is written to a hidden temp file and renamed when complete; a killed run leaves no file
  that looks complete, and its stale temp files are removed by the next run of that log.
* A bad log (missing file or column, empty sweep, unreadable map, single sweep, conflicting pose
  rows, a sweep without a pose, duplicated or too-close sweeps, implausible points…) is reported with
  its one-line error and the other logs are still processed; an earlier output file of a log that
  fails now is removed, so the folder (and its index) never holds a result the raw log no longer gives.
* A log with gaps in its sweeps (dropped sweeps) is split into segments (see
  :mod:`deltaflow.data.checks`); the summary counts the logs split and their segments.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from deltaflow.atomic_write import stale_temporaries
from deltaflow.data import schema
from deltaflow.data.av2.convert import NOMINAL_FRAME_RATE_HZ, convert_log
from deltaflow.data.av2.flow import GTOptions
from deltaflow.data.h5io import is_current_output, open_log
from deltaflow.data.index import write_index_files
from deltaflow.data.worker_pool import failure_message, frame_callback, run_jobs


@dataclass
class PreprocessSummary:
    logs_total: int = 0
    logs_written: list[str] = field(default_factory=list)
    logs_skipped: list[str] = field(default_factory=list)   # already complete (resume)
    logs_failed: dict[str, str] = field(default_factory=dict)  # log id → error message
    frames: int = 0        # frames written by this run
    points: int = 0
    seconds: float = 0.0
    index_counts: dict[str, int] = field(default_factory=dict)
    segments: dict[str, int] = field(default_factory=dict)  # log id → segments, logs split at gaps only

    @property
    def ok(self) -> bool:
        return not self.logs_failed

    def add_result(self, name: str, frames: int, points: int, segments: int, err: str | None) -> None:
        """One log's outcome (a failure is also printed, above the progress bars)."""
        if err is None:
            self.logs_written.append(name)
            self.frames += frames
            self.points += points
            if segments > 1:
                self.segments[name] = segments
        else:
            self.logs_failed[name] = err
            tqdm.write(f"error: {err}")

    def __str__(self) -> str:
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        lines = [
            f"logs: {self.logs_total} in shard, {len(self.logs_written)} written, "
            f"{len(self.logs_skipped)} already complete, {len(self.logs_failed)} failed",
            f"frames: {self.frames}, points: {self.points:,}, time: {self.seconds:.1f} s ({fps:.2f} frames/s)",
        ]
        if self.segments:
            total = sum(self.segments.values())
            detail = ", ".join(f"{k} {v}" for k, v in sorted(self.segments.items()))
            lines.append(f"gaps: {len(self.segments)} log(s) split at gaps in their sweeps, into {total} segments "
                         f"({detail})")
        else:
            lines.append("gaps: none (no log split)")
        if self.index_counts:
            lines.append("index: " + ", ".join(f"{k} {v}" for k, v in self.index_counts.items()))
        for log_id, err in self.logs_failed.items():
            lines.append(f"FAILED {log_id}: {err}")
        return "\n".join(lines)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` → (i, n) with 0 ≤ i < n."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/n (e.g. 0/8), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text}: need 0 <= i < n")
    return i, n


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


def is_complete(out_path: Path, raw_log: Path, options: GTOptions, with_eval_mask: bool) -> bool:
    """True when ``out_path`` is a finished file of this log with the same settings."""
    num_sweeps = len(list((raw_log / "sensors" / "lidar").glob("*.feather")))

    def same_log(r) -> bool:
        r.segment_starts  # a file whose segments do not fit it is redone (raises)
        return (bool(r.attrs.get(schema.ATTR_HAS_EVAL_MASK, False)) == with_eval_mask
                and num_sweeps == len(r.timestamps))
    return is_current_output(out_path, options, num_sweeps, check=same_log)


def _num_segments(out_path: Path) -> int:
    with open_log(out_path, warn_reference_frame=False) as r:
        return len(r.segment_starts)


# --- worker side -------------------------------------------------------------------------------

def _remove_stale_temps(out_path: Path) -> None:
    for stale in stale_temporaries(out_path):
        stale.unlink(missing_ok=True)


def _run_log(log_dir: str, out_path: str, options_json: str, eval_masks_dir: str | None, frame_rate_hz: float,
             compression: str | None, trust_poses: bool = False):
    """(log_id, frames, points, segments, error or None); never raises for a bad log."""
    log_id = Path(log_dir).name
    _remove_stale_temps(Path(out_path))
    try:
        result = convert_log(
            log_dir, out_path, GTOptions.model_validate_json(options_json), eval_masks_dir, frame_rate_hz,
            on_frame=frame_callback(), compression=compression, trust_poses=trust_poses,
        )
        return log_id, result.frames, result.points, result.segments, None
    except Exception as err:  # reported per log; the run goes on
        return log_id, 0, 0, 0, failure_message(err, log_id, f"log {log_id} ({log_dir})", out_path)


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
    t_start = time.perf_counter()
    options = options or GTOptions()
    i, n = shard
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"shard {i}/{n}: need 0 <= i < n")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not frame_rate_hz > 0:
        raise ValueError(f"frame rate must be > 0 Hz, got {frame_rate_hz}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    logs = list_raw_logs(raw_dir)[i::n]
    summary = PreprocessSummary(logs_total=len(logs))
    todo = []
    for log_dir in logs:
        out_path = out_dir / f"{log_dir.name}.h5"
        if not overwrite and is_complete(out_path, log_dir, options, eval_masks_dir is not None):
            summary.logs_skipped.append(log_dir.name)
            if (segments := _num_segments(out_path)) > 1:
                summary.segments[log_dir.name] = segments
        else:
            todo.append((str(log_dir), str(out_path)))
    total_frames = sum(len(list((Path(d) / "sensors" / "lidar").glob("*.feather"))) for d, _ in todo)
    args = (options.model_dump_json(), None if eval_masks_dir is None else str(eval_masks_dir), frame_rate_hz, compression,
            trust_poses)

    log_bar = tqdm(total=len(todo), desc="logs", unit="log", disable=not progress, position=0)
    frame_bar = tqdm(total=total_frames, desc="frames", unit="frame", disable=not progress, position=1)

    def record(result) -> None:
        summary.add_result(*result)
        log_bar.update(1)

    try:
        run_jobs(_run_log, [(d, o, *args) for d, o in todo], workers, frame_bar, record)
    finally:
        log_bar.close()
        frame_bar.close()
    if write_index:
        summary.index_counts = write_index_files(out_dir)
    summary.seconds = time.perf_counter() - t_start
    return summary
