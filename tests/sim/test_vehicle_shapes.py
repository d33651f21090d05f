"""Vehicles as unions of parts: inside their envelope, returns on their surfaces, and (the reason for
the parts) a bus or truck sliding along itself is no longer matched as well by zero motion."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.lidar import cast_sweep
from deltaflow.sim.config import SceneConfig
from deltaflow.sim.streets import CATEGORIES, generate_street_scene
from deltaflow.sim.vehicle_shapes import SHAPE_PARTS, WHEEL_DIAMETER_M, bus_parts, box_truck_parts, vehicle_parts
from tests.sim.helpers import car, lidar, scene, straight

UUID_A = "00000000-0000-4000-8000-00000000000a"


@pytest.mark.parametrize("category", [c for c, s in CATEGORIES.items() if s.shape in SHAPE_PARTS])
def test_every_part_lies_inside_the_envelope(category):
    spec = CATEGORIES[category]
    for lwh in (spec.lwh_min, spec.lwh_max, tuple(0.5 * (a + b) for a, b in zip(spec.lwh_min, spec.lwh_max))):
        half = 0.5 * np.array(lwh)
        for offset, part_half in vehicle_parts(spec.shape, np.array(lwh)):
            assert np.all(part_half > 0)
            assert np.all(np.abs(offset) + part_half <= half + 1e-9), (category, lwh, offset, part_half)


def test_bus_and_truck_parts_by_hand():
    parts = bus_parts(np.array([12.0, 2.5, 3.2]))
    # 3 skirt pieces, belt, glass band, round(12 / 1.4) + 1 = 10 pillars, roof, 2 axles × 2 wheels
    assert len(parts) == 3 + 1 + 1 + 10 + 1 + 4
    glass = parts[4]
    np.testing.assert_allclose(glass[1][1], 1.25 - 0.2)                     # set in from the 1.25 m side
    np.testing.assert_allclose(glass[0][2] - glass[1][2], -1.6 + 0.42 * 3.2)   # from the sill ...
    np.testing.assert_allclose(glass[0][2] + glass[1][2], -1.6 + 0.88 * 3.2)   # ... to the roof
    wheels = parts[-4:]
    np.testing.assert_allclose(sorted({float(o[0]) for o, _ in wheels}), [-6.0 + 3.2, 6.0 - 2.6])
    for o, h in wheels:
        np.testing.assert_allclose(abs(o[1]) + h[1], 1.25 - 0.1)            # outer face 0.1 m inside the body
        np.testing.assert_allclose(o[2] - h[2], -1.6)                       # on the envelope's floor
        np.testing.assert_allclose(2 * h[0], WHEEL_DIAMETER_M)
    cab, cargo = box_truck_parts(np.array([7.5, 2.4, 3.3]))[:2]
    np.testing.assert_allclose(cab[0][0] + cab[1][0], 3.75)                 # the cab is the front
    np.testing.assert_allclose(cab[0][0] - cab[1][0], 3.75 - 2.0)           # 2 m long
    np.testing.assert_allclose(cargo[0][0] + cargo[1][0], 3.75 - 2.0 - 0.3)  # a 0.3 m gap to the cargo box
    np.testing.assert_allclose(cargo[0][2] + cargo[1][2], 1.65)             # which is as tall as the envelope


def _vehicle(shape, category, lwh, lateral_m, speed_mps=8.0):
    a = car(UUID_A, straight(2.0, [-3.0, lateral_m], 0.0, speed_mps), lwh=lwh)
    a.shape, a.category = shape, category
    return a, scene([a], ego=straight(2.0, [0.0, 0.0], 0.0, 0.0))


@pytest.mark.parametrize("shape,category,lwh", [("bus", "BUS", (12.0, 2.55, 3.2)),
                                                 ("box_truck", "BOX_TRUCK", (7.5, 2.4, 3.3))])
def test_returns_lie_on_a_part_and_inside_the_annotated_box(shape, category, lwh):
    cfg, units = lidar(noise=0.0, step_deg=0.2)
    a, sc = _vehicle(shape, category, lwh, 7.0)
    ret = cast_sweep(sc, cfg, units, 0.5, np.random.default_rng(0))
    local = transform_points(inverse_se3(a.city_SE3_object(sc.ground, 0.5)),
                             transform_points(sc.city_SE3_ego(0.5), ret.points_ego[ret.object_id == 1]))
    on_part = np.zeros(len(local), bool)
    for offset, half in vehicle_parts(shape, a.size_lwh):
        rel = (np.abs(local - offset) / half).max(axis=1)
        on_part |= np.abs(rel - 1) < 1e-9
    assert len(local) > 1000 and on_part.all()
    assert np.all(np.abs(local) <= 0.5 * a.annotation_lwh)
    assert np.ptp(np.abs(local[:, 1])) >= 0.2 - 1e-9                        # the side is not one plane


@pytest.mark.parametrize("shape,category,lwh", [("bus", "BUS", (12.0, 2.55, 3.2)),
                                                 ("box_truck", "BOX_TRUCK", (7.5, 2.4, 3.3))])
def test_a_vehicle_sliding_along_itself_is_not_matched_by_zero_motion(shape, category, lwh):
    """Two sweeps 0.1 s apart of a vehicle at 8 m/s, 12 m beside a standing ego: mean distance from
    each point of the first sweep, unmoved or moved by the true 0.8 m, to the nearest of the second.
    A flat box's side fits unmoved almost as well as moved (only its ends tell; the aperture problem);
    the parts' edges across the travel direction make zero motion fit far worse than the truth."""
    cfg, units = lidar(noise=0.0, step_deg=0.2)
    ratio = {}
    for s in (shape, "box"):
        a, sc = _vehicle(s, category, lwh, 12.0)
        pts = []
        for t in (0.5, 0.6):
            r = cast_sweep(sc, cfg, units, t, np.random.default_rng(0))
            pts.append(transform_points(sc.city_SE3_ego(t), r.points_ego[r.object_id == 1]))
        tree = cKDTree(pts[1])
        ratio[s] = tree.query(pts[0])[0].mean() / tree.query(pts[0] + [0.8, 0.0, 0.0])[0].mean()
    assert ratio[shape] > 2.0 * ratio["box"], ratio


def test_streets_build_buses_and_trucks_from_parts():
    agents = [a for seed in range(4) for a in generate_street_scene(SceneConfig(), 40, np.random.default_rng(seed)).agents]
    shapes = {c: {a.shape for a in agents if a.category == c} for c in ("BUS", "BOX_TRUCK", "REGULAR_VEHICLE")}
    assert shapes == {"BUS": {"bus"}, "BOX_TRUCK": {"box_truck"}, "REGULAR_VEHICLE": {"car"}}
