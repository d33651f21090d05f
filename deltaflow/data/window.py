"""The frames of one sample window of a log, as ``model.predict`` takes them: the history of sweep
``pos`` inside its segment (LogFrames.history_positions), then P_t; numpy lists, oldest → newest.

Consecutive windows share all but one sweep, so a caller that walks a log passes one ``cache`` dict per
log: each sweep is then read once, not ``num_frames`` times, and the cache keeps only the sweeps of the
last window.
"""
from __future__ import annotations

import numpy as np

from deltaflow.data import schema
from deltaflow.data.h5io import LogReader
from deltaflow.data.index import LogFrames


def read_window(r: LogReader, lf: LogFrames, pos: int, num_frames: int, cache: dict | None = None):
    """(frames, poses, ground masks or None) of the window whose labelled sweep is ``pos``; ground masks
    are given only when every sweep of the window has one."""
    stamps = [lf.timestamps[p] for p in lf.history_positions(pos, num_frames)]
    cache = {} if cache is None else cache
    for t in stamps:
        if t not in cache:
            cache[t] = (r.read(t, schema.LIDAR), r.read(t, schema.POSE).astype(np.float64),
                        r.read(t, schema.GROUND_MASK).astype(bool) if r.has(t, schema.GROUND_MASK) else None)
    for t in [t for t in cache if t not in stamps]:   # the next window starts at or after this one
        del cache[t]
    sweeps = [cache[t] for t in stamps]
    grounds = [g for _, _, g in sweeps]
    return [p for p, _, _ in sweeps], [T for _, T, _ in sweeps], (None if any(g is None for g in grounds) else grounds)
