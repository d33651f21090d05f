"""The beam spacing of a spinning LiDAR from its points (deltaflow/data/beam_spacing.py), on scans ray-cast
by hand: the ground and a round wall 25 m away, seen by units with known beam angles."""
from __future__ import annotations

import numpy as np
import pytest

from deltaflow.data.beam_spacing import vertical_beam_spacing_deg

VLP16 = np.arange(-15.0, 16.0, 2.0)                 # 2° apart
HDL32 = np.linspace(-30.67, 10.67, 32)              # 1.33°
OS128 = np.linspace(-22.5, 22.5, 128)               # 0.354°


def scan(elevations_deg, height_m=1.8, azimuth_step_deg=0.2, wall_m=25.0, seed=0) -> np.ndarray:
    """Points (sensor at (0, 0, height_m)) where each beam first meets the ground z = 0 or the wall."""
    th, ph = np.meshgrid(np.radians(elevations_deg), np.radians(np.arange(0.0, 360.0, azimuth_step_deg)),
                         indexing="ij")
    th, ph = th.ravel(), ph.ravel()
    down = -np.sin(th)
    t = np.minimum(np.where(down > 0, height_m / np.maximum(down, 1e-9), np.inf), wall_m / np.cos(th))
    below_roof = height_m + t * np.sin(th) <= 10.0
    th, ph = th[below_roof], ph[below_roof]
    t = t[below_roof] + np.random.default_rng(seed).normal(0.0, 0.02, len(th))   # range noise
    d = np.stack([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), np.sin(th)], axis=1)
    return d * t[:, None] + [0.0, 0.0, height_m]


@pytest.mark.parametrize("beams, spacing", [(VLP16, 2.0), (HDL32, 1.3326), (OS128, 45.0 / 127)])
def test_spacing_of_known_units(beams, spacing):
    assert vertical_beam_spacing_deg(scan(beams), (0.0, 0.0, 1.8)) == pytest.approx(spacing, abs=0.03)


def test_lost_beams_widen_single_gaps_not_the_median():
    lost = np.delete(VLP16, [3, 4, 9, 12])
    assert vertical_beam_spacing_deg(scan(lost), (0.0, 0.0, 1.8)) == pytest.approx(2.0, abs=0.03)


def test_no_rings_no_answer():
    rng = np.random.default_rng(1)
    cloud = rng.uniform([-30, -30, -2], [30, 30, 5], (100_000, 3))     # points at every angle
    assert vertical_beam_spacing_deg(cloud, (0.0, 0.0, 1.8)) is None
    assert vertical_beam_spacing_deg(scan(VLP16)[:500], (0.0, 0.0, 1.8)) is None   # too few points
    assert vertical_beam_spacing_deg(np.zeros((0, 3)), (0.0, 0.0, 0.0)) is None
