"""Many logs → one HDF5 file each: the one driver of every multi-log source (AV2, Waymo, nuScenes, KITTI).

* ``shard=(i, n)``: log k of the list sorted by name goes to shard k mod n (cluster array jobs:
  ``--shard i/n`` on every ``deltaflow preprocess`` subcommand).
* Resume: a log whose file is finished and current (the source's ``is_complete``) is skipped.
* Each log is written atomically by a job (inline or in a worker pool: :mod:`.pool`) that never raises:
  a bad log is one line in the summary and the others go on; an earlier file of a log that fails now is
  removed, so the folder (and its index) never holds a result the raw log no longer gives. Stale temp
  files of a killed run are removed by the next run of that log.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from tqdm import tqdm

from deltaflow.atomic_write import stale_temporaries
from deltaflow.data.h5io import open_log
from deltaflow.data.index import write_index_files
from deltaflow.data.ingest.pool import failure_message, frame_callback, run_jobs
from deltaflow.data.ingest.writer import LogResult

# convert(spec, out_path, on_frame) → LogResult: a module-level function (workers import it by name)
Convert = Callable[[Any, str, "Callable[[], None] | None"], LogResult]


@dataclass
class LogJob:
    name: str                 # the log's name (its file's stem); shards and messages use it
    out: Path
    spec: Any                 # what ``convert`` needs, picklable
    where: str                # names the log in a failure message
    frames: int | Callable[[], int | None] | None = None   # for the frame bar (a function: counted only if run)

    def frame_count(self) -> int:
        return (self.frames() if callable(self.frames) else self.frames) or 0


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` → (i, n) with 0 ≤ i < n."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/n (e.g. 0/8), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text}: need 0 <= i < n")
    return i, n


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    i, n = shard
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"shard {i}/{n}: need 0 <= i < n")
    return i, n


def take_shard(items: list, shard: tuple[int, int], name: Callable[[Any], str] = lambda x: x.name) -> list:
    """Item k of ``items`` sorted by name, for every k ≡ i (mod n)."""
    i, n = check_shard(shard)
    return sorted(items, key=name)[i::n]


@dataclass
class PreprocessSummary:
    logs_total: int = 0
    logs_written: list[str] = field(default_factory=list)
    logs_skipped: list[str] = field(default_factory=list)   # already complete (resume)
    logs_failed: dict[str, str] = field(default_factory=dict)  # log name → error message
    frames: int = 0        # frames written by this run
    points: int = 0
    seconds: float = 0.0
    index_counts: dict[str, int] = field(default_factory=dict)
    segments: dict[str, int] = field(default_factory=dict)  # log name → segments, logs split at gaps only
    results: list[LogResult] = field(default_factory=list)  # every log of the shard, written, skipped or failed
    worker_seconds: float = 0.0     # summed over logs: conversion time of one worker
    show_worker_rate: bool = False
    unlisted: list[str] = field(default_factory=list)       # logs of the input no split lists (nuScenes)

    @property
    def ok(self) -> bool:
        return not self.logs_failed

    @property
    def ground(self) -> str:
        """The ground methods the written logs used."""
        return ", ".join(sorted({r.ground for r in self.results if r.error is None and not r.skipped and r.ground}))

    def add(self, r: LogResult) -> None:
        """One log's outcome (a failure is also printed, above the progress bars)."""
        self.results.append(r)
        self.worker_seconds += r.seconds
        if r.skipped:
            self.logs_skipped.append(r.name)
        elif r.error is None:
            self.logs_written.append(r.name)
            self.frames += r.frames
            self.points += r.points
        else:
            self.logs_failed[r.name] = r.error
            tqdm.write(f"error: {r.error}")
        if r.error is None and r.segments > 1:
            self.segments[r.name] = r.segments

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
        for name, err in self.logs_failed.items():
            lines.append(f"FAILED {name}: {err}")
        if self.show_worker_rate and self.worker_seconds > 0:
            lines.append(f"per worker: {self.frames / self.worker_seconds:.2f} frames/s "
                         f"({self.frames} frames in {self.worker_seconds:.1f} s of conversion)")
        if self.unlisted:
            lines.append(f"skipped {len(self.unlisted)} scene(s) in no official split: {', '.join(self.unlisted[:5])}")
        return "\n".join(lines)


def _segments_of(path: Path) -> int:
    with open_log(path, warn_reference_frame=False) as r:
        return len(r.segment_starts)


def _run_job(convert: Convert, name: str, where: str, spec: Any, out: str) -> LogResult:
    """One log; never raises for a bad log (the error is the result's)."""
    t0 = time.perf_counter()
    for stale in stale_temporaries(Path(out)):
        stale.unlink(missing_ok=True)
    try:
        r = convert(spec, out, frame_callback())
    except Exception as err:  # reported per log; the run goes on
        return LogResult(name=name, out=out, error=failure_message(err, name, where, out),
                         seconds=time.perf_counter() - t0)
    r.name, r.out, r.seconds = name, out, time.perf_counter() - t0
    return r


def run_logs(convert: Convert, jobs: list[LogJob], *, is_complete: Callable[[LogJob], bool], workers: int = 1,
             shard: tuple[int, int] = (0, 1), overwrite: bool = False, progress: bool = True, unit: str = "log",
             index_dirs: dict[str, Path] | None = None, summary: PreprocessSummary | None = None,
             t_start: float | None = None) -> PreprocessSummary:
    """Convert the shard's logs that are not already complete; write the index of each of ``index_dirs``
    (name prefix of its counts → folder) and return the summary."""
    t_start = time.perf_counter() if t_start is None else t_start
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    jobs = take_shard(jobs, shard)
    summary = summary or PreprocessSummary()
    summary.logs_total = len(jobs)
    todo = []
    for job in jobs:
        if not overwrite and is_complete(job):
            summary.add(LogResult(name=job.name, out=str(job.out), skipped=True, segments=_segments_of(job.out)))
        else:
            todo.append(job)
    log_bar = tqdm(total=len(todo), desc=f"{unit}s", unit=unit, disable=not progress, position=0)
    frame_bar = tqdm(total=sum(j.frame_count() for j in todo) or None, desc="frames", unit="frame",
                     disable=not progress, position=1)

    def record(r: LogResult) -> None:
        summary.add(r)
        log_bar.update(1)

    try:
        run_jobs(_run_job, [(convert, j.name, j.where, j.spec, str(j.out)) for j in todo], workers, frame_bar, record)
    finally:
        log_bar.close()
        frame_bar.close()
    for prefix, folder in (index_dirs or {}).items():
        if folder.is_dir():
            summary.index_counts.update({f"{prefix}{k}": v for k, v in write_index_files(folder).items()})
    summary.seconds = time.perf_counter() - t_start
    return summary
