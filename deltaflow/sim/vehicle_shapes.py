"""Vehicles as unions of upright boxes ("parts") inside the physical envelope ``size_lwh``.

Object frame: x forward, y left, z up, origin at the envelope's centre. Every part lies inside the
envelope, so every return is inside the annotated cuboid (the envelope grown by ANNOTATION_PAD_M)
and gets the object's rigid flow.

Why trucks and buses have parts: a flat-sided box sliding along itself looks the same in every
sweep (the aperture problem), so no method, supervised or not, can see its motion: simulated
buses and box trucks as plain boxes scored like zero flow for every model. Real ones do not look
like that: a cab apart from the cargo box, wheels set in from the body, wheel arches, window
pillars before the seats seen through the glass. Those edges across the direction of travel make
their motion observable.
"""
from __future__ import annotations

import numpy as np

Part = tuple[np.ndarray, np.ndarray]          # (offset of the part's centre, half extents), object frame

# "car": a body box of the full length and this share of the height, with a cabin of
# CABIN_LENGTH_SHARE of the length on top, set back by CABIN_SETBACK_SHARE of the length.
BODY_HEIGHT_SHARE = 0.55
CABIN_LENGTH_SHARE = 0.55
CABIN_SETBACK_SHARE = 0.1

WHEEL_DIAMETER_M = 0.95
WHEEL_WIDTH_M = 0.3
# A bus's side windows: a spinning LiDAR's returns there come mostly from the seats and people
# behind the glass, not from the glass itself, so the band between the pillars is this far in.
GLASS_INSET_M = 0.2


def _part(x0: float, x1: float, y_half: float, z0: float, z1: float) -> Part:
    """The box x ∈ [x0, x1], |y| ≤ y_half, z ∈ [z0, z1]."""
    return (np.array([0.5 * (x0 + x1), 0.0, 0.5 * (z0 + z1)]),
            np.array([0.5 * (x1 - x0), y_half, 0.5 * (z1 - z0)]))


def _wheels(x_axles: list[float], half_w: float, inset: float, bottom: float) -> list[Part]:
    """A wheel pair per axle: boxes WHEEL_DIAMETER_M long and high, their outer face ``inset`` inside the body."""
    r = 0.5 * WHEEL_DIAMETER_M
    y_mid = half_w - inset - 0.5 * WHEEL_WIDTH_M
    out = []
    for x in x_axles:
        for side in (1.0, -1.0):
            out.append((np.array([x, side * y_mid, bottom + r]), np.array([r, 0.5 * WHEEL_WIDTH_M, r])))
    return out


def car_parts(size_lwh: np.ndarray) -> list[Part]:
    """Body, then cabin."""
    l, w, h = (float(v) for v in size_lwh)
    body_h = BODY_HEIGHT_SHARE * h
    body = (np.array([0.0, 0.0, -0.5 * h + 0.5 * body_h]), np.array([0.5 * l, 0.5 * w, 0.5 * body_h]))
    cabin_l, cabin_h = CABIN_LENGTH_SHARE * l, h - body_h
    cabin = (np.array([-CABIN_SETBACK_SHARE * l, 0.0, 0.5 * h - 0.5 * cabin_h]),
             np.array([0.5 * cabin_l, 0.5 * w * 0.92, 0.5 * cabin_h]))
    return [body, cabin]


def box_truck_parts(size_lwh: np.ndarray) -> list[Part]:
    """Cab at the front, a gap, the cargo box on a narrower chassis, two axles with wheels set in."""
    l, w, h = (float(v) for v in size_lwh)
    front, rear, bottom, top = 0.5 * l, -0.5 * l, -0.5 * h, 0.5 * h
    cab_l = min(2.0, 0.3 * l)
    box_front = front - cab_l - 0.3
    deck = bottom + 0.75                                    # cargo floor above the wheels' tops
    return [
        _part(front - cab_l, front, 0.47 * w, bottom + 0.3, bottom + 0.78 * h),        # cab
        _part(rear, box_front, 0.5 * w, deck, top),                                     # cargo box
        _part(rear + 0.4, front - cab_l, 0.32 * w, bottom + 0.35, deck),                # chassis rails
        *_wheels([front - 0.55 * cab_l, rear + 0.22 * l], 0.5 * w, 0.08, bottom),
    ]


def bus_parts(size_lwh: np.ndarray) -> list[Part]:
    """Skirt with wheel arches, a belt, window pillars before the set-in glass band, roof; two axles."""
    l, w, h = (float(v) for v in size_lwh)
    front, rear, bottom, top = 0.5 * l, -0.5 * l, -0.5 * h, 0.5 * h
    axles = [front - 2.6, rear + 3.2]
    arch_half, arch_top = 0.6, bottom + WHEEL_DIAMETER_M + 0.05
    sill, roof = bottom + 0.42 * h, bottom + 0.88 * h
    parts = []
    edges = [rear] + [e for x in sorted(axles) for e in (x - arch_half, x + arch_half)] + [front]
    for x0, x1 in zip(edges[0::2], edges[1::2]):                                        # skirt between the arches
        parts.append(_part(x0, x1, 0.5 * w, bottom + 0.15, arch_top))
    parts.append(_part(rear, front, 0.5 * w, arch_top, sill))                            # belt
    parts.append(_part(rear, front, 0.5 * w - GLASS_INSET_M, sill, roof))                   # glass band
    n_pillars = max(2, int(round(l / 1.4)) + 1)
    for x in np.linspace(rear + 0.1, front - 0.1, n_pillars):                            # pillars
        parts.append(_part(x - 0.1, x + 0.1, 0.5 * w, sill, roof))
    parts.append(_part(rear, front, 0.5 * w, roof, top))                                 # roof
    parts += _wheels(axles, 0.5 * w, 0.1, bottom)
    return parts


SHAPE_PARTS = {"car": car_parts, "box_truck": box_truck_parts, "bus": bus_parts}


def vehicle_parts(shape: str, size_lwh: np.ndarray) -> list[Part]:
    """The parts of a vehicle ``shape`` (a key of SHAPE_PARTS) of envelope ``size_lwh``."""
    return SHAPE_PARTS[shape](np.asarray(size_lwh, dtype=np.float64))
