"""Frame indices over a folder of log files: all frames, frames with flow labels, eval frames.

Eval frames are those with an official ``eval_mask`` when the log has any, else every 5th frame with
flow (positions 0, 5, 10… of the log, the AV2 submission convention). Indices are rebuilt from the
files themselves (cheap: group and dataset names only), so shards writing into one folder never
fight over an index; :func:`write_index_files` also writes the reference's pickles.

A log split by gaps in its sweeps (``segment_starts``) never pairs a frame with the first frame of
the next segment: the ``flow`` and ``eval`` entries are frames whose successor is in their segment
(:meth:`LogFrames.has_successor`), and history stops at the segment's first frame
(:meth:`LogFrames.history_positions`). ``all`` lists every frame, as the reference's index does.
"""
from __future__ import annotations

import bisect
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path

from deltaflow.atomic_write import write_bytes
from deltaflow.data import schema
from deltaflow.data.h5io import open_log

EVAL_EVERY = 5


@dataclass
class LogFrames:
    """What one log file holds, in numeric time order."""

    path: Path
    log_id: str
    timestamps: list[int]
    has_flow: list[bool]
    has_eval_mask: list[bool]
    frame_interval_s: float
    is_reference_layout: bool
    segment_starts: list[int] = field(default_factory=lambda: [0])  # first position of each segment
    has_ssl: list[bool] = field(default_factory=list)   # self-supervision labels (schema.SSL_DYNAMIC)

    def segment_start(self, pos: int) -> int:
        return self.segment_starts[bisect.bisect_right(self.segment_starts, pos) - 1]

    def has_successor(self, pos: int) -> bool:
        """True when frame ``pos + 1`` exists in the same segment (a pair may be formed)."""
        return pos + 1 < len(self.timestamps) and self.segment_start(pos + 1) == self.segment_start(pos)

    def history_positions(self, pos: int, num_frames: int) -> list[int]:
        """Positions of a sample whose labelled frame is ``pos``: history ``pos − num_frames + 2 … pos``
        repeating the segment's first frame where it would reach before it, then ``pos + 1``."""
        first = self.segment_start(pos)
        return [max(pos - k, first) for k in range(num_frames - 2, -1, -1)] + [pos + 1]

    @property
    def eval_positions(self) -> list[int]:
        if any(self.has_eval_mask):
            return [i for i, m in enumerate(self.has_eval_mask) if m]
        return [i for i, f in enumerate(self.has_flow) if f and i % EVAL_EVERY == 0]


@dataclass
class FrameIndex:
    logs: list[LogFrames] = field(default_factory=list)

    def entries(self, kind: str) -> list[tuple[int, int]]:
        """(log position, frame position) pairs. ``all``: every frame; ``flow``: frames with labels;
        ``eval``: eval frames (see module doc); ``ssl``: frames with self-supervision labels whose
        successor has them too."""
        out = []
        for li, lf in enumerate(self.logs):
            n = len(lf.timestamps)
            if kind == "all":
                pos = range(n)
            elif kind == "flow":
                pos = [i for i in range(n) if lf.has_flow[i] and lf.has_successor(i)]
            elif kind == "eval":
                pos = [i for i in lf.eval_positions if lf.has_successor(i)]
            elif kind == "ssl":
                ssl = lf.has_ssl or [False] * n
                pos = [i for i in range(n) if ssl[i] and lf.has_successor(i) and ssl[i + 1]]
            else:
                raise ValueError(f"unknown index {kind!r}: use 'all', 'flow', 'eval' or 'ssl'")
            out.extend((li, i) for i in pos)
        return out


def list_log_files(paths_or_dir) -> list[Path]:
    """``*.h5`` log files of a folder (sorted; predictions files of ``deltaflow predict`` kept there are not
    logs and are left out), or the given file list."""
    if isinstance(paths_or_dir, (str, os.PathLike)):
        p = Path(paths_or_dir)
        if p.is_dir():
            from deltaflow.data.prediction_file import is_prediction_file

            found = sorted(f for f in p.glob("*.h5") if not f.name.startswith("."))
            files = [f for f in found if not is_prediction_file(f)]   # a FLOWS.h5 of `predict` kept beside them
            if not files:
                also = f" (only the predictions file {found[0].name})" if found else ""
                raise FileNotFoundError(f"{p}: no .h5 log files{also}")
            return files
        return [p]
    return [Path(x) for x in paths_or_dir]


def scan_log(path: Path) -> LogFrames:
    with open_log(path, warn_reference_frame=False) as r:
        ts = r.timestamps
        names = [set(r.datasets(t)) for t in ts]
        return LogFrames(
            path=Path(path), log_id=r.log_id, timestamps=ts,
            has_flow=[schema.FLOW in n for n in names],
            has_eval_mask=[schema.EVAL_MASK in n for n in names],
            frame_interval_s=r.frame_interval_s, is_reference_layout=r.is_reference_layout,
            segment_starts=r.segment_starts,
            has_ssl=[schema.SSL_DYNAMIC in n for n in names],
        )


def build_index(paths_or_dir) -> FrameIndex:
    return FrameIndex([scan_log(p) for p in list_log_files(paths_or_dir)])


def write_index_files(out_dir: str | Path) -> dict[str, int]:
    """Write the three index pickles of the reference layout; returns the entry counts."""
    out_dir = Path(out_dir)
    # Unlike build_index, an empty folder (every log failed) gives empty indices, not an error.
    index = FrameIndex([scan_log(p) for p in sorted(out_dir.glob("*.h5")) if not p.name.startswith(".")])
    counts = {}
    for name, kind in ((schema.INDEX_ALL, "all"), (schema.INDEX_FLOW, "flow"), (schema.INDEX_EVAL, "eval")):
        rows = [[index.logs[li].log_id, str(index.logs[li].timestamps[fi])] for li, fi in index.entries(kind)]
        write_bytes(out_dir / name, pickle.dumps(rows))
        counts[kind] = len(rows)
    return counts
