"""Procedural streets: the categories, sizes and speeds asked for, smooth motion, and no near contacts."""
import numpy as np
import pytest

from deltaflow.sim.config import SceneConfig
from deltaflow.sim.lidar import LidarUnit, cast_sweep
from deltaflow.sim.presets import get_preset
from deltaflow.sim.streets import CATEGORIES, CLEARANCE_M, EGO_SIZE_LWH, generate_street_scene
from deltaflow.sim.structures import KERB_GAP_M

FRAMES = 150


@pytest.fixture(scope="module")
def scenes():
    return [generate_street_scene(SceneConfig(), FRAMES, np.random.default_rng(s)) for s in range(3)]


def _corners(xy, yaw, half):
    """(…, 4, 2) rectangle corners."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    u = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.asarray(half)[..., None, :]
    return xy[..., None, :] + np.stack([c * u[..., 0] - s * u[..., 1], s * u[..., 0] + c * u[..., 1]], -1)


def _gap(A, B):
    """Distance between two convex quadrilaterals (…, 4, 2) that do not intersect: min vertex–edge distance."""
    def vertex_edge(P, Q):
        a, b = Q, np.roll(Q, -1, axis=-2)                              # edges of Q
        ab = b - a
        ap = P[..., :, None, :] - a[..., None, :, :]
        t = np.clip((ap * ab[..., None, :, :]).sum(-1) / (ab * ab).sum(-1)[..., None, :], 0, 1)
        d = ap - t[..., None] * ab[..., None, :, :]
        return np.sqrt((d * d).sum(-1)).min(axis=(-1, -2))
    return np.minimum(vertex_edge(A, B), vertex_edge(B, A))


def test_the_issue_categories_appear_with_plausible_sizes_and_speeds(scenes):
    seen = set()
    for sc in scenes:
        for a in sc.agents:
            spec = CATEGORIES[a.category]
            assert np.all(a.size_lwh >= np.array(spec.lwh_min) - 1e-9) and np.all(a.size_lwh <= spec.lwh_max)
            assert a.trajectory.max_speed() <= spec.speed[1] + 1e-6
            seen.add(a.category)
        static = [a for a in sc.agents if a.trajectory.is_static]
        assert 5 <= len(static) < len(sc.agents)                      # parked cars, bollards, standing people
    assert {"REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "PEDESTRIAN", "BICYCLIST", "MOTORCYCLIST",
            "WHEELED_DEVICE", "BOLLARD", "CONSTRUCTION_CONE"} <= seen


def test_motion_is_smooth(scenes):
    for sc in scenes:
        for traj in [sc.ego_trajectory] + [a.trajectory for a in sc.agents]:
            v = np.diff(traj.xy, axis=0) / 0.01
            accel = np.linalg.norm(np.diff(v, axis=0), axis=1) / 0.01
            assert accel.max() < 5.0 + 1e-6                            # ≤ 4 m/s² braking, small turns
            assert np.abs(np.diff(traj.yaw)).max() / 0.01 < 1.0       # yaw rate < 1 rad/s


def test_footprints_keep_their_distance_at_every_frame(scenes):
    t = np.arange(FRAMES) * 0.1
    for sc in scenes:
        tracks = [(*sc.ego_trajectory.at(t), EGO_SIZE_LWH[:2] / 2)]
        tracks += [(*a.trajectory.at(t), a.size_lwh[:2] / 2) for a in sc.agents]
        boxes = [_corners(xy, yaw, h) for xy, yaw, h in tracks]          # (T, 4, 2) each
        n = len(boxes)
        i, j = np.triu_indices(n, 1)
        A = np.stack([boxes[k] for k in i], 1)                           # (T, P, 4, 2)
        B = np.stack([boxes[k] for k in j], 1)
        assert _gap(A, B).min() >= CLEARANCE_M - 1e-6
        # …and from every static structure at ground level (poles, trunks as circles; walls, bushes as boxes);
        # kerbs (0.15 m high, below every annotation box) only KERB_GAP_M; structures ≥ 2.3 m up (awnings,
        # sign panels, upper floors, tree crowns) are above every agent that can reach them.
        st = sc.static
        low_cyl = st.cyl_base[:, 2] < sc.ground.height(st.cyl_base[:, :2]) + 0.5       # not tree crowns
        cyl_xy, cyl_r = st.cyl_base[low_cyl, :2], st.cyl_radius[low_cyl]
        bottom = st.box_center[:, 2] - st.box_half[:, 2] - sc.ground.height(st.box_center[:, :2])
        kerb = np.array([sc.static_kind[int(i)] == "kerb" for i in st.box_id])
        assert kerb.any()
        kerb_boxes = _corners(st.box_center[kerb, :2], st.box_yaw[kerb], st.box_half[kerb, :2])
        low = (bottom < 2.3) & ~kerb
        assert (low | kerb).sum() < len(bottom)                                          # elevated ones exist
        walls = _corners(st.box_center[low, :2], st.box_yaw[low], st.box_half[low, :2])  # (S, 4, 2)
        walls_c, walls_h = st.box_center[low, :2], st.box_half[low, :2]
        for xy, yaw, h in tracks:
            rel = cyl_xy[None] - xy[:, None]                                            # (T, C, 2)
            c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
            local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
            outside = np.linalg.norm(np.maximum(np.abs(local) - h, 0.0), axis=-1)      # centre → rectangle
            assert (outside - cyl_r).min() >= CLEARANCE_M - 1e-6
            box = _corners(xy, yaw, h)                                                  # (T, 4, 2)
            # Only pairs whose bounding circles come within the clearance can violate it.
            for corners, centres, halves, gap in ((walls, walls_c, walls_h, CLEARANCE_M),
                                                   (kerb_boxes, st.box_center[kerb, :2], st.box_half[kerb, :2], KERB_GAP_M)):
                reach = np.linalg.norm(h) + np.linalg.norm(halves, axis=1) + gap
                ti, si = np.nonzero(np.linalg.norm(xy[:, None] - centres[None], axis=-1) < reach[None])
                if len(ti):
                    assert _gap(box[ti], corners[si]).min() >= gap - 1e-6


def test_av2_preset_resembles_the_av2_rig():
    cfg = get_preset("av2")
    sc = generate_street_scene(cfg.scene, 2, np.random.default_rng(0))
    units = [LidarUnit.from_config(u) for u in cfg.lidar.units]
    ret = cast_sweep(sc, cfg.lidar, units, 0.0, np.random.default_rng(0))
    assert [u.name for u in units] == ["up_lidar", "down_lidar"]
    assert 80_000 < len(ret.object_id) < 125_000                     # real AV2 sweeps: ≈ 100k points
    assert set(np.unique(ret.laser_number)) <= set(range(64)) and ret.laser_number.max() >= 32
    hdl = get_preset("hdl64")
    assert len(hdl.lidar.units) == 1 and len(hdl.lidar.units[0].elevations_deg) == 64
