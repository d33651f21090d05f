"""Per-log conversion jobs run inline or in a process pool, with one frame progress bar fed by the workers.

Used by the one driver (:mod:`deltaflow.data.ingest.driver`): a job converts one log and returns a
result (it never raises for a bad log: see ``failure_message``); the parent records each result
as it arrives. Jobs report frames through ``frame_callback()``, which works the same inline and in a
worker.
"""
from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

_progress = None      # in a worker: the parent's queue; inline: the frame bar; otherwise None


def frame_callback() -> Callable[[], None] | None:
    """What a job calls once per frame written (None outside ``run_jobs``)."""
    q = _progress
    return (lambda: q.put(1)) if q is not None else None


def failure_message(err: BaseException, name: str, where: str, out_path: str | Path) -> str:
    """One line for a log that failed, naming it; its earlier output (no longer what the raw log
    gives) is removed and the line says so."""
    msg = " ".join(str(err).split())  # one line, whatever raised
    if name not in msg and where not in msg:
        msg = f"{where}: {type(err).__name__}: {msg}"
    if Path(out_path).is_file():
        Path(out_path).unlink()
        msg += f" (removed its earlier output {out_path})"
    return msg


def pool_context(preload: Sequence[str] = ()):
    """Workers never fork the caller (it may hold threads or open HDF5 files). A fork server, started
    once with the job's module imported, forks clean workers cheaply; elsewhere workers are spawned."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__, *preload])
        return ctx
    return mp.get_context("spawn")


def run_jobs(fn: Callable, jobs: Sequence[tuple], workers: int, frame_bar, record: Callable) -> None:
    """``record(fn(*job))`` for every job, in order inline (one worker or one job), else as they finish."""
    global _progress
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            _progress = _InlineProgress(frame_bar)
            try:
                record(fn(*job))
            finally:
                _progress = None
        return
    ctx = pool_context([fn.__module__])
    q = ctx.Queue()
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx,
                             initializer=_init_worker, initargs=(q,)) as pool:
        pending = {pool.submit(fn, *job) for job in jobs}
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            _drain(q, frame_bar)
            for fut in done:
                record(fut.result())
        _drain(q, frame_bar)


def _init_worker(q) -> None:
    global _progress
    _progress = q


class _InlineProgress:
    def __init__(self, bar):
        self.bar = bar

    def put(self, k: int) -> None:
        self.bar.update(k)


def _drain(q, bar) -> None:
    while True:
        try:
            bar.update(q.get_nowait())
        except (queue.Empty, EOFError, OSError):
            return
