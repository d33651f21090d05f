"""ICP-Flow: the published settings in the preset, rigid movers and static structure of a built scene, and
the real AV2 pair scored by three-way EPE."""
import numpy as np
import pytest

import deltaflow
from deltaflow.models.networks.icpflow import ICPFlow, ICPFlowConfig
from tests.models.test_deflow import one_thread  # noqa: F401 - fixture
from tests.models.test_nsfp import score_real_pair
from tests.ops.test_rigid_registration import box_surface, motion
from deltaflow.ops.rigid_registration import transform

pytestmark = pytest.mark.usefixtures("one_thread")


def test_presets_hold_the_published_settings_and_nothing_trains():
    model = deltaflow.load("icp-flow", device="cpu")
    c = model.config
    assert isinstance(model, ICPFlow) and sum(p.numel() for p in model.parameters()) == 0
    assert (c.thres_dist, c.translation_frame, c.thres_iou, c.max_points, c.min_cluster_size, c.thres_box,
            c.thres_rot, c.thres_error, c.max_clusters, c.icp_iterations) == (
        0.1, 1.67, 0.2, 10000, 20, 0.1, 0.1, 0.2, 200, 100)
    fast = deltaflow.load("icp-flow-fast", device="cpu").config
    assert (fast.max_points, fast.icp_iterations) == (2000, 30)
    with pytest.raises(ValueError, match="two-frame method"):
        ICPFlowConfig(num_frames=5)
    with pytest.raises(ValueError, match="nms_kernel must be odd"):
        ICPFlowConfig(nms_kernel=10)


def scene(seed=0):
    """Two sweeps (identity poses, ground already removed): four static boxes, a car driving 1.2 m forward
    while turning 4°, a second one 0.6 m sideways, a pole-like mover 1.4 m (its two sweeps far enough apart
    to be two clusters, matched in the dynamic stage); each sweep samples the surfaces anew."""
    static = [((-12.0, 6.0, 1.0), (6.0, 0.4, 2.0)), ((15.0, -8.0, 1.5), (0.4, 8.0, 3.0)),
              ((8.0, 12.0, 2.0), (0.5, 0.5, 4.0)), ((-6.0, -14.0, 1.0), (3.0, 3.0, 2.0))]
    cars = [((4.0, 0.0, 0.8), motion(4.0, [1.2, 0.1, 0.0]), (4.0, 1.8, 1.5)),
            ((-5.0, 3.5, 0.8), motion(0.0, [0.0, 0.6, 0.0]), (4.0, 1.8, 1.5)),
            ((0.0, -6.0, 0.9), motion(0.0, [1.4, 0.0, 0.0]), (0.4, 0.4, 1.7))]   # clusters apart: a dynamic pair
    frames, gt_static = [], []
    for f in (0, 1):
        pts, flow, is_static = [], [], []
        for k, (centre, size) in enumerate(static):
            p = box_surface(1500, size, seed=10 * seed + 2 * k + f) + centre
            pts.append(p), flow.append(np.zeros_like(p)), is_static.append(np.ones(len(p), bool))
        for k, (centre, T, size) in enumerate(cars):
            p = box_surface(3000 if size[0] > 1 else 600, size, seed=100 + 10 * seed + 2 * k + f)  # object frame
            if f == 1:
                p = transform(p, T)
            world = p + centre
            pts.append(world)
            flow.append(transform(world - centre, T) + centre - world)
            is_static.append(np.zeros(len(p), bool))
        frames.append((np.concatenate(pts).astype(np.float32), np.concatenate(flow), np.concatenate(is_static)))
    return frames


def test_rigid_movers_and_static_structure_of_a_built_scene():
    (p0, gt, static), (p1, _, _) = scene()
    model = ICPFlow(ICPFlowConfig())
    flow = model.predict([p0, p1], [np.eye(4), np.eye(4)])
    epe = np.linalg.norm(flow - gt, axis=1)
    r = model.last_report[0]
    assert r["static_matches"] >= 6 and r["dynamic_matches"] >= 1
    assert epe[static].max() < 0.05                  # static boxes matched with themselves, near-identity
    assert epe[~static].mean() < 0.03                # the movers' rigid motion recovered
    again = ICPFlow(ICPFlowConfig()).predict([p0, p1], [np.eye(4), np.eye(4)])
    assert np.array_equal(flow, again)               # seeded: the same answer twice


def test_ground_and_out_of_range_points_get_ego_flow():
    (p0, _, _), (p1, _, _) = scene()
    ego = motion(2.0, [1.0, 0.0, 0.0])
    ground = np.zeros(len(p0), bool)
    ground[:100] = True
    far = p0.copy()
    far[100:110] += [200.0, 0, 0]
    model = ICPFlow(ICPFlowConfig(point_cloud_range=(-51.2, -51.2, -3, 51.2, 51.2, 6)))
    flow = model.predict([far, p1], [np.eye(4), ego], [ground, np.zeros(len(p1), bool)])
    inv = np.linalg.inv(ego)
    ego_flow = transform(far.astype(np.float64), inv) - far
    assert np.allclose(flow[:110], ego_flow[:110], atol=1e-5)


@pytest.mark.slow
def test_real_pair_three_way_epe(reference_frame):
    """The real AV2 pair, the whole ±51.2 m range, `icp-flow-fast` (the published clustering and acceptance).
    Published ICP-Flow on AV2 val: three-way 0.0806 m, Mean Dynamic 0.4047."""
    ref = reference_frame
    model = deltaflow.load("icp-flow-fast", device="cpu")
    flow = model.predict([ref["pc0"], ref["pc1"]], [ref["city_SE3_ego0"], ref["city_SE3_ego1"]],
                         [ref["is_ground0"], ref["is_ground1"]])
    _, res = score_real_pair(ref, flow, 51.2)
    tw, r = res["method"], model.last_report[0]
    print(f"\nICP-Flow real pair: three-way {tw['mean']:.4f} m (FD {tw['FD']:.4f}, FS {tw['FS']:.4f}, "
          f"BS {tw['BS']:.4f}); ego {res['ego']['mean']:.4f}; {r}")
    assert tw["mean"] <= 0.09
    assert tw["FD"] < 0.4 * res["ego"]["FD"] and tw["FS"] <= 0.03
