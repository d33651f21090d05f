"""Domain randomisation: each simulated log's own sensor and traffic, drawn around a preset."""
from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from deltaflow.sim import simulate_dataset
from deltaflow.sim.presets import get_preset
from deltaflow.sim.randomise import DomainRandomisation


def test_draw_stays_within_the_ranges_and_leaves_the_preset_alone():
    base = get_preset("av2")
    before = base.model_dump()
    dr = DomainRandomisation()
    for k in range(20):
        c = dr.draw(base, np.random.default_rng(k))
        assert 0.0 <= c.lidar.dropout <= 0.2
        assert 0.005 <= c.lidar.range_noise_m <= min(0.03, c.lidar.range_noise_clip_m)
        for unit, orig in zip(c.lidar.units, base.lidar.units):
            n = len(unit.elevations_deg)
            assert round(32 * 0.85) <= n <= 32
            assert set(unit.elevations_deg) <= set(orig.elevations_deg)
            assert orig.azimuth_step_deg / 1.4 - 1e-9 <= unit.azimuth_step_deg <= orig.azimuth_step_deg / 0.7 + 1e-9
        dz = [u.translation_m[2] - o.translation_m[2] for u, o in zip(c.lidar.units, base.lidar.units)]
        assert -0.3 <= dz[0] <= 0.4 and dz[0] == pytest.approx(dz[1])   # the rig moves as one
        assert 0.3 * 10 - 0.5 <= c.scene.num_moving_vehicles <= 1.8 * 10 + 0.5
    assert base.model_dump() == before


def test_draw_is_a_function_of_the_generator():
    base, dr = get_preset("vlp16"), DomainRandomisation()
    a, b = dr.draw(base, np.random.default_rng(3)), dr.draw(base, np.random.default_rng(3))
    assert a.model_dump() == b.model_dump()
    assert a.model_dump() != dr.draw(base, np.random.default_rng(4)).model_dump()


def test_fixed_bounds_fix_the_value_and_min_beams_holds():
    dr = DomainRandomisation(beam_dropout=(0.9, 0.9), return_dropout=(0.05, 0.05), range_noise_m=(0.01, 0.01),
                             density_scale=(2.0, 2.0), mount_height_offset_m=(0.1, 0.1), traffic_scale=(0.0, 0.0),
                             min_beams=8)
    c = dr.draw(get_preset("vlp16"), np.random.default_rng(0))
    assert len(c.lidar.units[0].elevations_deg) == 8
    assert c.lidar.dropout == 0.05 and c.lidar.range_noise_m == 0.01
    assert c.lidar.units[0].azimuth_step_deg == pytest.approx(0.1)
    assert c.lidar.units[0].translation_m[2] == pytest.approx(1.85)
    assert c.scene.num_moving_vehicles == 0 and c.scene.num_cross_vehicles == 0


@pytest.mark.parametrize("bad", [{"beam_dropout": (0.5, 0.2)}, {"return_dropout": (0.0, 1.0)},
                                 {"density_scale": (-1.0, 1.0)}, {"unknown": 1}])
def test_impossible_ranges_are_refused(bad):
    with pytest.raises(ValidationError):
        DomainRandomisation(**bad)


def test_rig_presets_have_their_beam_counts():
    assert len(get_preset("os128").lidar.units[0].elevations_deg) == 128
    assert get_preset("vlp16").lidar.units[0].elevations_deg == [float(e) for e in range(-15, 16, 2)]


def test_simulated_logs_record_their_randomisation_and_resume_checks_it(tmp_path):
    dr = DomainRandomisation()
    logs = simulate_dataset(tmp_path / "raw", num_logs=2, num_frames=2, seed=5, preset="tiny", progress=False,
                            randomise=dr)
    manifest = json.loads((tmp_path / "raw" / "simulation.json").read_text())
    assert manifest["randomise"] == dr.model_dump(mode="json")
    plain = simulate_dataset(tmp_path / "plain", num_logs=2, num_frames=2, seed=5, preset="tiny", progress=False)
    assert [p.name for p in logs] == [p.name for p in plain]   # the same log ids, other sensors
    sizes = [sum(f.stat().st_size for f in (p / "sensors" / "lidar").iterdir()) for p in (logs[0], plain[0])]
    assert sizes[0] != sizes[1]
    with pytest.raises(ValueError, match="different randomise"):
        simulate_dataset(tmp_path / "raw", num_logs=2, num_frames=2, seed=5, preset="tiny", progress=False)
