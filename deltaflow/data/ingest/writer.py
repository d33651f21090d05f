"""The shared steps of one log, whatever its source: the writer of :mod:`deltaflow.data.ingest`.

1. Times: strictly increasing, gaps split the log into segments (``checks.sweep_timing``).
2. Poses against the scans (``pose_check.verify_poses``): before anything is written when the source
   offers random access to its frames, else on the frames kept while the log streams by; either way
   before the file is committed, so poses that do not fit leave no file (unless ``trust_poses``).
3. Per frame: coordinates (``checks.check_coordinates``), ground (the source's map, else the fit, the
   method used tallied per log), ego motion and the source's labels for each pair within a segment.
4. One HDF5 file (``h5io.LogWriter``: atomic), with the typed attributes plus what was measured.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from deltaflow.atomic_write import discard
from deltaflow.config import StrictModel
from deltaflow.data import schema
from deltaflow.data.checks import check_coordinates, sweep_timing
from deltaflow.data.ground import GroundTally
from deltaflow.data.h5io import LogWriter, segment_starts_attr
from deltaflow.data.ingest.frames import TIME_UNITS, Frame, LogPlan
from deltaflow.data.pose_check import pair_positions, verify_poses
from deltaflow.geometry import relative_pose


class LogResult(StrictModel):
    """One log's outcome, the same for every source (``extra``: what only one source measures)."""

    name: str = ""
    out: str = ""
    frames: int = 0
    points: int = 0
    segments: int = 1
    labelled: int = 0                 # frames with labels
    nan_points_dropped: int = 0
    ground: str = ""                  # the ground method(s) used (GroundTally.describe)
    pose_check: str = ""
    pose_source: str | None = None
    seconds: float = 0.0
    error: str | None = None          # one line: the log failed (the driver records it, the run goes on)
    skipped: bool = False             # already complete (resume)
    extra: dict[str, Any] = {}

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def summary(self, **more) -> dict[str, Any]:
        """The dict the one-log readers return (their CLI prints it)."""
        return {**self.model_dump(exclude={"extra", "error", "skipped", "name", "labelled"}),
                "frames_per_s": self.frames_per_s, **self.extra, **more}


def write_log(plan: LogPlan, out_path: str | Path, *, trust_poses: bool = False, compression: str | None = None,
              on_frame: Callable[[], None] | None = None, progress: bool = False) -> LogResult:
    """Write ``out_path`` from ``plan``; raises ``plan.error`` (one line) on bad input, leaving no new file.

    BLAS runs on one thread meanwhile (restored after): its products here are (N, 3) × (3, 3) and smaller,
    where more threads finish no sooner and spin (a KITTI sequence took 2× the CPU time for the same wall
    time), and the pool's workers are the parallelism."""
    with threadpool_limits(limits=1, user_api="blas"):
        return _write_log(plan, out_path, trust_poses=trust_poses, compression=compression, on_frame=on_frame,
                          progress=progress)


def _write_log(plan: LogPlan, out_path: str | Path, *, trust_poses: bool, compression: str | None,
               on_frame: Callable[[], None] | None, progress: bool) -> LogResult:
    t0 = time.perf_counter()
    n, where, error = len(plan.stamps), plan.where, plan.error
    fmt, per_second = TIME_UNITS[plan.time_unit]
    timing = plan.timing or sweep_timing(plan.stamps, plan.names.__getitem__, fmt, where, error)
    pairs = pair_positions(n, timing.has_successor)
    check = None
    if plan.check_points is not None:      # random access: fail before writing anything
        check = verify_poses(plan.check_points, plan.poses, pairs, names=plan.names, where=where, trust=trust_poses,
                             error=error)
    keep = {*pairs, *(i + 1 for i in pairs)} if check is None else set()
    attrs = plan.attrs.to_h5(timing.nominal_interval / per_second if per_second else None)
    attrs[schema.ATTR_SEGMENT_STARTS] = segment_starts_attr([plan.keys[i] for i in timing.starts])
    if check is not None:
        attrs[schema.ATTR_POSE_CHECK] = check.summary()
    kept, poses, tally = {}, [], GroundTally()
    points = dropped = labelled = 0
    frames = iter(tqdm(plan.frames(), total=n, desc=plan.desc, disable=not progress))

    def read(i: int) -> Frame:
        f = next(frames, None)
        if f is None:
            raise error(f"{where}: {n} frames listed, but only {i} read")
        if f.where is not None:
            check_coordinates(f.points if f.precise is None else f.precise, f.where, error=error)
        return f

    with LogWriter(out_path, attrs, compression=compression) as w:
        cur = read(0)
        for i in range(n):
            nxt = read(i + 1) if i + 1 < n else None
            poses.append(cur.pose)
            precise = cur.points if cur.precise is None else cur.precise
            if i in keep:
                kept[i] = precise
            if cur.ground is not None:
                gm, used = cur.ground, "map"
            else:
                gm, used = plan.ground.mask(precise, i, cur.ground_frame)
            tally.add(used)
            arrays = {schema.LIDAR: cur.points, schema.GROUND_MASK: gm, schema.POSE: cur.pose, **cur.arrays}
            if nxt is not None and timing.has_successor(i):   # never a pair across a gap
                arrays[schema.EGO_MOTION] = relative_pose(nxt.pose, cur.pose)
                pair = plan.labels(cur, nxt, arrays) if plan.labels is not None else {}
                if pair is None:
                    del arrays[schema.EGO_MOTION]
                else:
                    arrays.update(pair)
                    labelled += bool(pair)
            w.add_frame(plan.keys[i], arrays)
            points += len(cur.points)
            dropped += cur.dropped
            if on_frame is not None:
                on_frame()
            cur = nxt
        if check is None:   # streamed: the kept frames, before the file is committed
            check = verify_poses(kept.__getitem__, np.stack(poses), pairs, names=plan.names, where=where,
                                 trust=trust_poses, error=error)
            w.attrs_update({schema.ATTR_POSE_CHECK: check.summary()})
        w.attrs_update({schema.ATTR_GROUND_METHOD: tally.describe()})
    return LogResult(out=str(out_path), frames=n, points=points, segments=timing.num_segments, labelled=labelled,
                     nan_points_dropped=dropped, ground=tally.describe(), pose_check=check.summary(),
                     pose_source=plan.attrs.pose_source, seconds=time.perf_counter() - t0)


@contextmanager
def replacing(out_path: str | Path) -> Iterator[None]:
    """A one-log reader's run: on any failure an earlier file at ``out_path`` goes too (it is no longer
    what the input gives)."""
    try:
        yield
    except BaseException:
        discard(Path(out_path))
        raise
