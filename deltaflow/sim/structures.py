"""Static street content: facades, kerbs, street furniture and vegetation, placed along both sides.

Street frame as in :mod:`deltaflow.sim.streets` (s along the road, l to the left). Across the street
from the centre line: lanes and parking (|l| ≤ 9.4), the kerb (9.4–9.6, 0.15 m high), the sidewalk
with poles, signs and furniture near the kerb and near the frontage (9.6–13.4), the frontage with
hedges, fences, low walls and trees (13.4–15) and the buildings (beyond 14.5). Cross streets
(intersections) cut through everything but the ground; kerbs open at crosswalks.

What makes these streets usable for LiDAR odometry is what real ones have: structure that changes
along the road (facade units of varying setback and height, pilasters, recesses, alleys, poles,
signs, trunks, furniture) rather than long uniform walls.
"""
from __future__ import annotations

import numpy as np

from deltaflow.sim.scene import SurfaceProps

KERB_L = (9.4, 9.6)           # |l| of the kerb stone
KERB_HEIGHT_M = 0.15
KERB_PIECE_M = 4.0            # flat pieces follow the sloped ground within ±slope·2 m
# An agent may come this close to a kerb (not CLEARANCE_M): the kerb top stays below every agent's
# grown annotation box bottom except within the box's 0.15 m of horizontal growth, plus noise.
KERB_GAP_M = 0.2
CROSS_STREET_HALF_M = 13.4    # cross streets: lanes + sidewalks, measured from their centre line
CROSSWALK_HALF_M = 2.5        # kerb opening at a crosswalk
FACADE_L = (14.5, 18.0)       # front line of the facade units
SIGN_PANEL_BOTTOM_M = 2.4     # above every sidewalk agent's grown box


def _surface(b, lo_hi, noise_scale=1.0, porosity=0.0) -> SurfaceProps:
    return SurfaceProps(b.uniform(lo_hi), noise_scale=noise_scale, porosity=porosity)


def _runs(s0: float, s1: float, gaps: list[tuple[float, float]]):
    """Sub-intervals of [s0, s1] outside the gaps (cross streets)."""
    out, s = [], s0
    for g0, g1 in sorted(gaps):
        if g1 <= s:
            continue
        if g0 > s:
            out.append((s, min(g0, s1)))
        s = max(s, g1)
        if s >= s1:
            break
    if s < s1:
        out.append((s, s1))
    return [(a, c) for a, c in out if c - a > 1.0]


def build_structures(b) -> None:
    """Every static structure of the street, into builder ``b`` (see ``streets._Builder``)."""
    s0, s1 = b.s_range
    runs = _runs(s0, s1, [(x - CROSS_STREET_HALF_M - 1.0, x + CROSS_STREET_HALF_M + 1.0) for x in b.intersections])
    for side in (-1.0, 1.0):
        for a, c in runs:
            _kerbs(b, side, a, c)
            _facades(b, side, a, c)
            _frontage(b, side, a, c)
            _sidewalk_furniture(b, side, a, c)
        for x in b.intersections:
            _corner_buildings(b, side, x)
            _traffic_lights(b, side, x)


def _kerbs(b, side: float, a: float, c: float) -> None:
    openings = sorted(b.crosswalks)
    s = a
    l = side * 0.5 * sum(KERB_L)
    width = KERB_L[1] - KERB_L[0]
    while s < c - 0.5:
        piece = min(KERB_PIECE_M, c - s)
        # `s < x + half`, the very sum that `s = x + half` below assigns: `s - half < x` may hold again
        # after it by one ulp and loop forever (seen with seed 1000)
        blocked = next((x for x in openings if s < x + CROSSWALK_HALF_M and x < s + piece + CROSSWALK_HALF_M), None)
        if blocked is not None:
            if blocked - CROSSWALK_HALF_M > s + 0.5:
                piece = blocked - CROSSWALK_HALF_M - s
            else:
                s = blocked + CROSSWALK_HALF_M
                continue
        sc = s + 0.5 * piece
        z = b.ground_z(sc, l, piece)
        b.add_box(sc, l, piece, width, z, (b.ground_z(sc, l) + 0.3 + KERB_HEIGHT_M) - z,
                  _surface(b, (40.0, 90.0)), kind="kerb",
                  footprint_half_l=0.5 * width + KERB_GAP_M - b.clearance_m)   # < 0: the occupancy pads it
        s += piece


def _facades(b, side: float, a: float, c: float) -> None:
    """Blocks of facade units: varying setback, height and depth; recesses, pilasters, alleys."""
    rng = b.rng
    s = a + b.uniform((0.0, 6.0))
    while s < c:
        width = b.uniform((5.0, 16.0))
        width = min(width, c - s)
        if width < 2.0:
            break
        if rng.random() < b.building_density:
            front = side * b.uniform(FACADE_L)
            depth = b.uniform((6.0, 18.0))
            height = b.uniform((3.5, 22.0))
            surf = _surface(b, (30.0, 95.0))
            sc = s + 0.5 * width
            lc = front + side * 0.5 * depth
            z = b.ground_z(sc, lc, width + depth)
            if rng.random() < 0.3 and height > 6.0:       # ground floor recessed under the upper floors
                recess = b.uniform((1.0, 2.5))
                floor_h = b.uniform((3.0, 4.2))
                g = b.ground_z(sc, lc)
                b.add_box(sc, lc + side * 0.5 * recess, width, depth - recess, z, (g + 0.3 + floor_h) - z + 0.05,
                          surf, kind="building")
                b.add_box(sc, lc, width, depth, g + 0.3 + floor_h, height - floor_h, surf, kind="building",
                          footprint=False)             # upper floors: ≥ 3 m up, beyond the sidewalk
            else:
                b.add_box(sc, lc, width, depth, z, height + 0.3 + (b.ground_z(sc, lc) - z), surf, kind="building")
            if rng.random() < 0.5:                        # pilasters / columns along the front
                step = b.uniform((2.5, 5.0))
                k = s + 0.5 * step
                while k < s + width - 0.3:
                    d = b.uniform((0.2, 0.45))
                    b.add_box(k, front - side * 0.5 * d, 0.4, d, b.ground_z(k, front), height + 0.3, surf,
                              kind="building")
                    k += step
            if rng.random() < 0.25 and height > 4.0:      # an awning or balcony line over the frontage
                d = b.uniform((0.8, 1.6))
                b.add_box(sc, front - side * 0.5 * d, width * b.uniform((0.5, 1.0)), d,
                          b.ground_z(sc, front) + 0.3 + b.uniform((2.9, 3.6)), 0.25,
                          _surface(b, (20.0, 70.0)), kind="building", footprint=False)
        gap = b.uniform((0.0, 1.0)) if rng.random() < 0.6 else b.uniform((2.0, 8.0))   # party walls or alleys
        s += width + gap


def _corner_buildings(b, side: float, x: float) -> None:
    """Buildings lining the cross street at intersection ``x`` (their long axis along l)."""
    rng = b.rng
    for sgn in (-1.0, 1.0):
        l = side * b.uniform(FACADE_L)
        while abs(l) < b.world_half_width - 2.0:
            length = b.uniform((6.0, 15.0))
            if rng.random() < b.building_density:
                depth = b.uniform((6.0, 15.0))
                sc = x + sgn * (CROSS_STREET_HALF_M + b.uniform((1.0, 3.0)) + 0.5 * depth)
                lc = l + side * 0.5 * length
                z = b.ground_z(sc, lc, length + depth)
                b.add_box(sc, lc, depth, length, z, b.uniform((3.5, 20.0)) + 0.3 + (b.ground_z(sc, lc) - z),
                          _surface(b, (30.0, 95.0)), kind="building")
            l += side * (length + b.uniform((0.0, 4.0)))


def _traffic_lights(b, side: float, x: float) -> None:
    for sgn in (-1.0, 1.0):
        if b.rng.random() < 0.7:
            s, l = x + sgn * (CROSS_STREET_HALF_M - 0.8), side * 10.2
            pole_h = b.uniform((3.5, 5.5))
            z = b.ground_z(s, l)
            b.add_cyl(s, l, b.uniform((0.08, 0.14)), z, pole_h + 0.3, _surface(b, (60.0, 120.0)), kind="pole")
            b.add_box(s, l - side * 0.1, 0.35, 0.35, z + 0.3 + pole_h - 1.0, 1.0, _surface(b, (20.0, 60.0)),
                      kind="sign", footprint=False)


def _frontage(b, side: float, a: float, c: float) -> None:
    """Between sidewalk and facades: hedges, fences, low walls, trees with volume, bushes."""
    cfg, rng = b.cfg, b.rng
    s = a
    while s < c:                                           # hedges, fences and low walls in runs
        length = min(b.uniform((4.0, 25.0)), c - s)
        r = rng.random()
        l = side * b.uniform((13.6, 14.2))
        if r < 0.25:
            h, d = b.uniform((0.7, 1.8)), b.uniform((0.5, 1.1))
            for k in range(int(np.ceil(length / 5.0))):     # pieces: the hedge top wanders
                piece = length / int(np.ceil(length / 5.0))
                sc = s + (k + 0.5) * piece
                b.add_box(sc, l, piece, d, b.ground_z(sc, l, piece), h * b.uniform((0.85, 1.15)) + 0.3,
                          _surface(b, (10.0, 35.0), noise_scale=3.0, porosity=0.35), kind="hedge")
        elif r < 0.45:
            h = b.uniform((1.0, 2.0))
            for k in range(int(np.ceil(length / 10.0))):
                piece = length / int(np.ceil(length / 10.0))
                sc = s + (k + 0.5) * piece
                b.add_box(sc, l, piece, 0.06, b.ground_z(sc, l, piece), h + 0.3,
                          _surface(b, (50.0, 140.0), porosity=b.uniform((0.3, 0.7))), kind="fence")
                b.add_cyl(sc - 0.5 * piece, l, 0.05, b.ground_z(sc - 0.5 * piece, l), h + 0.4,
                          _surface(b, (60.0, 140.0)), kind="fence")
        elif r < 0.6:
            n = int(np.ceil(length / 10.0))
            for k in range(n):
                piece = length / n
                sc = s + (k + 0.5) * piece
                b.add_box(sc, l, piece, 0.3, b.ground_z(sc, l, piece), b.uniform((0.6, 2.5)) + 0.3,
                          _surface(b, (30.0, 80.0)), kind="wall")
        s += length + b.uniform((1.0, 12.0))
    s = a + b.uniform(b.spacing(cfg.tree_spacing_m))
    while s < c:                                           # trees: trunk + an irregular porous crown
        l = side * b.uniform((13.0, 13.3)) if rng.random() < 0.5 else side * b.uniform((14.4, 16.0))
        trunk_h = b.uniform((2.8, 4.0))
        z = b.ground_z(s, l)
        b.add_cyl(s, l, b.uniform((0.12, 0.3)), z, trunk_h + 0.3, _surface(b, (20.0, 40.0)), kind="tree")
        crown_r = b.uniform((1.2, 3.0))
        for _ in range(int(rng.integers(2, 5))):        # overlapping blobs: volume, not a single can
            dx, dy = rng.normal(0.0, 0.35 * crown_r, 2)
            r = crown_r * b.uniform((0.5, 0.9))
            b.add_cyl(s + dx, l + dy, r, z + 0.3 + trunk_h + b.uniform((-0.2, 0.8)), b.uniform((1.2, 3.5)),
                      _surface(b, (10.0, 30.0), noise_scale=3.0, porosity=0.45), kind="tree", footprint=False)
        s += b.uniform(b.spacing(cfg.tree_spacing_m))
    s = a + b.uniform(b.spacing(cfg.bush_spacing_m))
    while s < c:                                           # bushes: clusters of small porous boxes
        for _ in range(int(rng.integers(3, 7))):
            ds, dl, h = b.uniform((0.4, 1.2)), b.uniform((0.4, 0.8)), b.uniform((0.4, 1.2))
            sc, lc = s + b.uniform((-1.5, 1.5)), side * b.uniform((13.9, 14.6))
            b.add_box(sc, lc, ds, dl, b.ground_z(sc, lc, ds), h + 0.3,
                      _surface(b, (10.0, 35.0), noise_scale=3.0, porosity=0.3), kind="bush",
                      yaw_street=b.uniform((0.0, np.pi)))
        s += b.uniform(b.spacing(cfg.bush_spacing_m))


# Street furniture: (kind, length, width, height) of boxes, or radius for cylinders.
_FURNITURE = (
    ("bin", "box", (0.5, 0.7), (0.5, 0.7), (0.9, 1.2)),
    ("bench", "box", (1.5, 2.0), (0.5, 0.7), (0.45, 0.9)),
    ("utility box", "box", (0.5, 1.0), (0.3, 0.6), (1.0, 1.6)),
    ("hydrant", "cyl", (0.12, 0.18), None, (0.6, 0.8)),
    ("parking meter", "cyl", (0.06, 0.1), None, (1.2, 1.5)),
    ("planter", "cyl", (0.3, 0.6), None, (0.4, 0.8)),
)


def _sidewalk_furniture(b, side: float, a: float, c: float) -> None:
    cfg, rng = b.cfg, b.rng
    s = a + b.uniform(b.spacing(cfg.pole_spacing_m))
    while s < c:                                           # street lights at the kerb
        l = side * 10.0
        b.add_cyl(s, l, b.uniform((0.1, 0.2)), b.ground_z(s, l), b.uniform((5.0, 9.0)),
                  _surface(b, (60.0, 110.0)), kind="pole")
        s += b.uniform(b.spacing(cfg.pole_spacing_m))
    s = a + b.uniform(b.spacing(cfg.sign_spacing_m))
    while s < c:                                           # signs: a thin post and a panel facing traffic
        l = side * b.uniform((9.9, 10.2))
        z = b.ground_z(s, l)
        post_h = b.uniform((SIGN_PANEL_BOTTOM_M + 0.5, 3.4))
        b.add_cyl(s, l, b.uniform((0.03, 0.06)), z, post_h + 0.3, _surface(b, (80.0, 160.0)), kind="sign")
        w, h = b.uniform((0.5, 0.9)), b.uniform((0.4, 0.8))
        bottom = max(SIGN_PANEL_BOTTOM_M, post_h - h)
        b.add_box(s + 0.05, l + side * 0.5 * w - side * 0.1, 0.03, w, z + 0.3 + bottom, h,
                  _surface(b, (150.0, 250.0)), kind="sign", footprint=False)   # retro-reflective
        s += b.uniform(b.spacing(cfg.sign_spacing_m))
    s = a + b.uniform(b.spacing(cfg.clutter_spacing_m))
    while s < c:                                           # furniture near the kerb or the frontage
        kind, shape, d0, d1, hh = _FURNITURE[int(rng.integers(len(_FURNITURE)))]
        near_kerb = rng.random() < 0.5
        if shape == "box":
            ds, dl, h = b.uniform(d0), b.uniform(d1), b.uniform(hh)
            if kind == "bench":                           # benches face the street
                ds, dl = max(ds, dl), min(ds, dl)
            l = side * ((9.9 + 0.5 * dl) if near_kerb else (13.3 - 0.5 * dl))
            b.add_box(s, l, ds, dl, b.ground_z(s, l, ds), h + 0.3, _surface(b, (25.0, 120.0)), kind="furniture")
        else:
            r, h = b.uniform(d0), b.uniform(hh)
            l = side * ((9.9 + r) if near_kerb else (13.3 - r))
            b.add_cyl(s, l, r, b.ground_z(s, l), h + 0.3, _surface(b, (25.0, 150.0)), kind="furniture")
        s += b.uniform(b.spacing(cfg.clutter_spacing_m))
