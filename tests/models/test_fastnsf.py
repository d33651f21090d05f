"""FastNSF: the nearest-distance objective by hand, its gradient, the published settings in the preset, the
optimisation on a rigidly moved copy of the real AV2 frame, and the real pair scored by three-way EPE."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.models.networks.fastnsf import FastNSF, FastNSFConfig, nearest_distance
from tests.models.test_deflow import one_thread  # noqa: F401 - fixture
from tests.models.test_nsfp import rigid_copy_of_real_frame, score_real_pair

pytestmark = pytest.mark.usefixtures("one_thread")


def test_nearest_distance_by_hand_and_its_gradient():
    x = torch.tensor([[0.0, 0, 0], [3.0, 4, 0]], requires_grad=True)
    y = torch.tensor([[0.0, 0, 1], [3.0, 0, 0]])
    for method in ("kdtree", "cdist"):
        d = nearest_distance(x, y, method)
        assert d.tolist() == pytest.approx([1.0, 4.0])     # not squared, not truncated
    nearest_distance(x, y, "kdtree").mean().backward()
    # d‖x − n‖/dx = (x − n)/‖x − n‖, halved by the mean
    assert torch.allclose(x.grad, torch.tensor([[0, 0, -0.5], [0, 0.5, 0]]))


def test_presets_hold_the_published_settings_and_nothing_trains():
    model = deltaflow.load("fastnsf-published", device="cpu")
    c = model.config
    assert isinstance(model, FastNSF)
    assert (c.filter_size, c.layer_size, c.iterations, c.lr, c.min_delta, c.early_patience, c.max_points) == (
        128, 8, 5000, 8e-3, 5e-5, 30, None)
    assert sum(p.numel() for p in model.parameters()) == 0
    default = deltaflow.load("fastnsf", device="cpu").config      # the same, fitted to 16,384 points a frame
    assert default.model_dump() == c.model_copy(update={"max_points": 16384}).model_dump()
    fast = deltaflow.load("fastnsf-fast", device="cpu").config
    assert (fast.max_points, fast.early_patience) == (8192, 10)
    with pytest.raises(ValueError, match="two-frame method"):
        FastNSFConfig(num_frames=3)
    with pytest.raises(ValueError, match="truncate_dist"):
        FastNSFConfig(truncate_dist=2.0)                 # NSFP's Chamfer setting is not FastNSF's


def test_recovers_a_rigid_motion_of_the_real_frame(reference_frame):
    pc0, pc1, gt = rigid_copy_of_real_frame(reference_frame)
    model = FastNSF(FastNSFConfig(iterations=500, progress=False, point_cloud_range=(-30, -30, -5, 30, 30, 5)))
    flow = model.predict([pc0, pc1], [np.eye(4), np.eye(4)])
    epe = np.linalg.norm(flow - gt, axis=1)
    r = model.last_report[0]
    print(f"\nFastNSF rigid copy: EPE {epe.mean():.4f} m (median {np.median(epe):.4f}), {r['iterations']} "
          f"iterations, {r['seconds']:.1f} s")
    assert epe.mean() < 0.06 and np.median(epe) < 0.02


@pytest.mark.slow
def test_real_pair_three_way_epe(reference_frame):
    """The real AV2 pair within 10 m, the prior fitted to 4,096 points per frame (≤ 300 iterations): the
    optimisation finds the movers (FD well under ego-motion flow's) and leaves the static world near zero."""
    ref = reference_frame
    R = 10.0
    model = FastNSF(FastNSFConfig(iterations=300, max_points=4096, progress=False,
                                  point_cloud_range=(-R, -R, -3, R, R, 3)))
    flow = model.predict([ref["pc0"], ref["pc1"]], [ref["city_SE3_ego0"], ref["city_SE3_ego1"]],
                         [ref["is_ground0"], ref["is_ground1"]])
    _, res = score_real_pair(ref, flow, R)
    tw, r = res["method"], model.last_report[0]
    print(f"\nFastNSF real pair: three-way {tw['mean']:.4f} m (FD {tw['FD']:.4f}, FS {tw['FS']:.4f}, "
          f"BS {tw['BS']:.4f}); ego {res['ego']['mean']:.4f}; {r['iterations']} iterations, {r['seconds']:.1f} s")
    assert tw["mean"] <= 0.15
    assert tw["FD"] < 0.7 * res["ego"]["FD"]
