"""What makes the streets realistic: content kinds, kerbs, cross streets, density, the ego body's
attitude, the road relief and vehicle shapes (each checked against its definition)."""
from collections import Counter

import numpy as np
import pytest

from deltaflow.geometry import inverse_se3, transform_points
from deltaflow.sim.config import SceneConfig
from deltaflow.sim.lidar import cast_sweep
from deltaflow.sim.scene import GroundPlane
from deltaflow.sim.vehicle_shapes import car_parts
from deltaflow.sim.streets import generate_street_scene
from deltaflow.sim.structures import KERB_HEIGHT_M, KERB_L
from tests.sim.helpers import car, lidar, scene, straight

UUID_A = "00000000-0000-4000-8000-00000000000a"


@pytest.fixture(scope="module")
def streets():
    return [generate_street_scene(SceneConfig(), 40, np.random.default_rng(s)) for s in range(4)]


def test_every_kind_of_street_content_appears(streets):
    kinds = Counter(k for sc in streets for k in sc.static_kind.values())
    for kind in ("building", "kerb", "pole", "sign", "tree", "hedge", "fence", "bush", "furniture"):
        assert kinds[kind] > 0, kind
    cats = Counter(a.category for sc in streets for a in sc.agents)
    for c in ("REGULAR_VEHICLE", "PEDESTRIAN", "BICYCLE", "BICYCLIST"):
        assert cats[c] > 0
    parked = [a for sc in streets for a in sc.agents if a.trajectory.is_static and a.shape == "car"]
    assert len(parked) >= 4                                              # parked vehicles at the kerb


def test_kerbs_stand_0_15_m_above_the_road_along_its_edge(streets):
    for sc in streets:
        st = sc.static
        ids = [i for i, k in enumerate(st.box_id) if sc.static_kind[int(k)] == "kerb"]
        top = st.box_center[ids, 2] + st.box_half[ids, 2]
        np.testing.assert_allclose(top - sc.ground.height(st.box_center[ids, :2]), KERB_HEIGHT_M, atol=1e-9)
        l = np.abs(sc.street.to_street(st.box_center[ids, :2])[:, 1])
        np.testing.assert_allclose(l, 0.5 * sum(KERB_L), atol=1e-9)
        assert np.all(2 * st.box_half[ids, 0] <= 4.0 + 1e-9)               # short flat pieces on the slope


def test_facades_vary_in_setback_and_height(streets):
    for sc in streets:
        st = sc.static
        ids = [i for i, k in enumerate(st.box_id) if sc.static_kind[int(k)] == "building"]
        heights = 2 * st.box_half[ids, 2]
        front = np.abs(sc.street.to_street(st.box_center[ids, :2])[:, 1]) - st.box_half[ids, 1]
        assert np.ptp(heights) > 8.0 and np.ptp(front[front < 20]) > 2.0


def test_cross_streets_cut_the_frontage_and_carry_cross_traffic():
    found = 0
    for seed in range(8):
        cfg = SceneConfig(intersection_prob=1.0, intersection_spacing_m=(60.0, 80.0))
        b_scene = generate_street_scene(cfg, 40, np.random.default_rng(seed))
        st = b_scene.static
        sl = b_scene.street.to_street(st.box_center[:, :2])
        heading = b_scene.street.heading
        cross = [a for a in b_scene.agents
                 if not a.trajectory.is_static and abs(np.cos(a.trajectory.yaw[0] - heading)) < 1e-6]
        found += len(cross)
        kerb = np.array([b_scene.static_kind[int(k)] == "kerb" for k in st.box_id])
        # Somewhere along the street there is a ≥ 20 m stretch with no kerb (a cross street).
        s_k = np.sort(sl[kerb & (sl[:, 1] > 0), 0])
        assert np.diff(s_k).max() > 20.0
    assert found > 0


def test_density_scales_traffic_and_furniture():
    def counts(lo_hi):
        n_agents, n_furniture = 0, 0
        for seed in range(3):
            sc = generate_street_scene(SceneConfig(density_range=lo_hi), 40, np.random.default_rng(seed))
            n_agents += len(sc.agents)
            n_furniture += sum(k == "furniture" for k in sc.static_kind.values())
        return n_agents, n_furniture
    sparse, dense = counts((0.5, 0.5)), counts((1.5, 1.5))
    assert dense[0] > 1.5 * sparse[0] and dense[1] > 2.0 * sparse[1]


def test_ego_stands_on_the_slope_and_pitches_and_rolls_on_its_suspension():
    cfg = SceneConfig(max_slope=0.02, body_motion_deg=(0.0, 0.0), ego_stop_prob=0.0)
    sc = generate_street_scene(cfg, 20, np.random.default_rng(5))
    up = np.array([-sc.ground.gx, -sc.ground.gy, 1.0]) / np.linalg.norm([-sc.ground.gx, -sc.ground.gy, 1.0])
    for t in (0.0, 0.7, 1.5):
        T = sc.city_SE3_ego(t)
        np.testing.assert_allclose(T[:3, 2], up, atol=1e-12)              # body z = ground normal
        xy, yaw = sc.ego_trajectory.at(t)
        assert abs(np.arctan2(T[1, 0], T[0, 0]) - (yaw + np.pi) % (2 * np.pi) + np.pi) < 1e-3
        np.testing.assert_allclose(T[2, 3], sc.ground.height(xy), atol=1e-12)
    moving = generate_street_scene(SceneConfig(body_motion_deg=(0.3, 0.3), ego_stop_prob=0.0, ego_speed_mps=(8.0, 8.0)),
                                   20, np.random.default_rng(5))
    tilt = [np.degrees(np.arccos(np.clip(moving.city_SE3_ego(t)[:3, 2] @ up_of(moving), -1, 1)))
            for t in np.arange(0.0, 1.9, 0.1)]
    assert 0.02 < max(tilt) <= 0.3 * 1.5 * np.sqrt(2) + 1e-9           # two modes (1 + 0.5) per axis, at most


def up_of(sc):
    n = np.array([-sc.ground.gx, -sc.ground.gy, 1.0])
    return n / np.linalg.norm(n)


def test_road_relief_moves_ground_returns_by_at_most_its_amplitude():
    rng = np.random.default_rng(0)
    relief = dict(relief_k=rng.normal(0, 3.0, (6, 2)), relief_amp=np.full(6, 0.02 / 6), relief_phase=rng.uniform(0, 6, 6))
    cfg, units = lidar(noise=0.0)
    sc = scene([], ego=straight(0.0, [0.0, 0.0], 0.0, 0.0), ground=GroundPlane(0.0, 0.0, 0.0, **relief))
    ret = cast_sweep(sc, cfg, units, 0.0, np.random.default_rng(0))
    city = transform_points(sc.city_SE3_ego(0.0), ret.points_ego)
    z = city[ret.object_id == 0, 2]
    assert np.abs(z).max() <= 0.02 + 1e-9 and z.std() > 0.003
    near = np.linalg.norm(city[:, :2], axis=1) < 15.0                  # steep rays: first order is exact to µm
    g = sc.ground.relief(city[(ret.object_id == 0) & near, :2])
    assert np.abs(city[(ret.object_id == 0) & near, 2] - g).max() < 2e-4


def test_vehicle_returns_lie_on_its_body_or_cabin():
    cfg, units = lidar(noise=0.0, step_deg=0.2)
    a = car(UUID_A, straight(0.0, [9.0, 3.0], 0.4, 0.0))
    a.shape = "car"
    sc = scene([a], ego=straight(0.0, [0.0, 0.0], 0.0, 0.0))
    ret = cast_sweep(sc, cfg, units, 0.0, np.random.default_rng(0))
    local = transform_points(inverse_se3(a.city_SE3_object(sc.ground, 0.0)),
                             transform_points(sc.city_SE3_ego(0.0), ret.points_ego[ret.object_id == 1]))
    on_part = np.zeros(len(local), bool)
    for offset, half in car_parts(a.size_lwh):
        rel = np.abs(local - offset) / half
        on_part |= (rel.max(axis=1) <= 1 + 1e-9) & (np.abs(rel.max(axis=1) - 1) < 1e-9)
    assert len(local) > 100 and on_part.all()
    (_, body_half), (cabin_off, cabin_half) = car_parts(a.size_lwh)
    upper = local[:, 2] > -0.5 * a.size_lwh[2] + 2 * body_half[2] + 1e-6
    assert upper.any() and np.all(np.abs(local[upper, 0] - cabin_off[0]) <= cabin_half[0] + 1e-9)   # the cabin is shorter
