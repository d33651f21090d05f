"""Static street structures (deltaflow/sim/structures.py)."""
from __future__ import annotations

import numpy as np
import pytest

from deltaflow.sim import structures


class _KerbBuilder:
    """The part of streets._Builder that _kerbs uses: flat ground, boxes recorded as (s, length)."""

    def __init__(self, crosswalks):
        self.crosswalks = crosswalks
        self.clearance_m = 0.5
        self.rng = np.random.default_rng(0)
        self.pieces: list[tuple[float, float]] = []

    def uniform(self, lo_hi):
        return float(self.rng.uniform(*lo_hi))

    def ground_z(self, s, l, spread=0.0):
        return 0.0

    def add_box(self, s, l, ds, dl, z_bottom, height, surface, kind, **_):
        assert kind == "kerb"
        self.pieces.append((s - 0.5 * ds, s + 0.5 * ds))


# The run and crosswalk of the first held-out log of the self-supervised benchmark (seed 1000): with
# `s - half < x`, s = x + half satisfied it again by one ulp and the kerb loop never ended.
@pytest.mark.parametrize("crosswalks", [[14.09741213461937, 34.04318745191049, 56.84318745191049], [0.1], []])
def test_kerb_pieces_cover_the_run_outside_crosswalk_openings_and_end(crosswalks):
    a, c = -120.0, 31.04318745191049
    b = _KerbBuilder(crosswalks)
    structures._kerbs(b, -1.0, a, c)
    half = structures.CROSSWALK_HALF_M
    assert b.pieces, "no kerb at all"
    for lo, hi in b.pieces:
        assert 0 < hi - lo <= structures.KERB_PIECE_M + 1e-9
        for x in crosswalks:                              # nothing inside an opening
            assert hi <= x - half + 1e-9 or lo >= x + half - 1e-9
    covered = sum(hi - lo for lo, hi in b.pieces)
    openings = sum(max(0.0, min(c, x + half) - max(a, x - half)) for x in crosswalks)
    assert covered == pytest.approx(c - a - openings, abs=0.5)   # the last < 0.5 m may stay bare
