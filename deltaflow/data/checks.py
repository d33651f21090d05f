"""Checks of raw inputs shared by the readers (AV2 and the folder reader).

* Sweep timing: timestamps must be strictly increasing and no closer than half the log's nominal
  period (the median sweep interval); an interval longer than ``GAP_FACTOR`` × the nominal period is a
  gap (dropped sweeps) and splits the log into segments. No pair, flow label or history window crosses
  a gap; the segments are stored in each file (``schema.ATTR_SEGMENT_STARTS``).
* Points: coordinates must be plausible metres in a sensor/ego frame (none beyond ``MAX_ABS_COORD_M``,
  not all zero).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

logger = logging.getLogger(__name__)

GAP_FACTOR = 1.5          # an interval above 1.5 × the median interval is a gap
MIN_INTERVAL_FACTOR = 0.5  # an interval below half the median is a duplicated or stray sweep
MAX_ABS_COORD_M = 5000.0   # lidar returns lie within a few hundred metres of the sensor
MAX_NAN_SHARE = 0.9        # organised clouds have many no-return (NaN) points, but not nearly all of them


@dataclass(frozen=True)
class SweepTiming:
    """Segments of a log: ``starts`` are the positions of each segment's first sweep (``starts[0] == 0``)."""

    num_sweeps: int
    nominal_interval: float   # median interval, in timestamp units (0 for a single sweep)
    starts: tuple[int, ...]

    @property
    def num_segments(self) -> int:
        return len(self.starts)

    def has_successor(self, pos: int) -> bool:
        """True when sweep ``pos + 1`` exists and belongs to the same segment (a pair may be formed)."""
        return pos + 1 < self.num_sweeps and (pos + 1) not in self.starts


def sweep_timing(stamps: list[int], name: Callable[[int], str], interval: Callable[[float], str],
                 where: str, error: type[ValueError] = ValueError) -> SweepTiming:
    """Check the numeric sweep times ``stamps`` (in reading order) and find the gaps.

    ``name(i)`` words sweep i (e.g. its file), ``interval(dt)`` an interval (e.g. "200.0 ms"),
    ``where`` prefixes messages. Raises ``error`` for a duplicated, decreasing or too-close sweep.
    """
    if len(stamps) < 2:
        return SweepTiming(len(stamps), 0.0, (0,))
    dt = np.diff(np.asarray(stamps, dtype=object)).astype(np.float64)  # exact for ns timestamps
    bad = np.flatnonzero(dt <= 0)
    if len(bad):
        i = int(bad[0])
        what = "the same time" if dt[i] == 0 else "decreasing times"
        raise error(f"{where}: sweeps {name(i)} and {name(i + 1)} have {what} ({stamps[i]}, {stamps[i + 1]}): "
                    f"timestamps must be strictly increasing")
    nominal = float(np.median(dt))
    close = np.flatnonzero(dt < MIN_INTERVAL_FACTOR * nominal)
    if len(close):
        i = int(close[0])
        raise error(f"{where}: sweeps {name(i)} and {name(i + 1)} are {interval(dt[i])} apart, under half the "
                    f"nominal {interval(nominal)} (the median interval): a duplicated or stray sweep")
    gaps = np.flatnonzero(dt > GAP_FACTOR * nominal)
    for i in gaps:
        logger.warning("%s: gap of %s between sweeps %s and %s (nominal %s: about %d missing): the log is split "
                       "there; no pair, label or history crosses it", where, interval(dt[i]), name(int(i)),
                       name(int(i) + 1), interval(nominal), max(round(dt[i] / nominal) - 1, 1))
    return SweepTiming(len(stamps), nominal, (0, *(int(i) + 1 for i in gaps)))


def check_coordinates(xyz: np.ndarray, where: str, hint: str | Callable[[], str] = "",
                      error: type[ValueError] = ValueError) -> None:
    """Raise ``error`` when finite coordinates are implausible: beyond ``MAX_ABS_COORD_M`` or all zero.
    ``hint`` (or a function giving it, called only for an error) ends the message: the likely cause."""
    if len(xyz) == 0:
        return
    absval = np.abs(xyz)
    far = absval > MAX_ABS_COORD_M
    if far.any():
        rows = int(far.any(axis=1).sum())
        col = "xyz"[int(np.argmax(far.sum(axis=0)))]
        why = (hint() if callable(hint) else hint) or ": not metres in the sensor frame?"
        raise error(f"{where}: {rows:,} of {len(xyz):,} points beyond {MAX_ABS_COORD_M:,.0f} m (column {col}, "
                    f"largest |value| {float(absval.max()):.3g}){why}")
    if not absval.any():
        why = hint() if callable(hint) else hint
        raise error(f"{where}: every point is (0, 0, 0) in x, y, z: a zero-filled sweep{why}")
