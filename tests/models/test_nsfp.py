"""NSFP: the truncated Chamfer, nearest neighbours, early stopping, gradients under predict/inference
mode, and the optimisation on the real AV2 frame (rigid copy; real pair scored by three-way EPE)."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.geometry import se3_from_rt
from deltaflow.metrics import SceneFlowEvaluator
from deltaflow.models.base import frames_from_numpy
from deltaflow.models.networks.nsfp import NSFP, EarlyStopping, NSFPConfig, nearest_index, optimisation_report, truncated_chamfer
from tests.models.test_deflow import one_thread  # noqa: F401 - fixture

pytestmark = pytest.mark.usefixtures("one_thread")



def yaw(deg, t):
    a = np.deg2rad(deg)
    return se3_from_rt(np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]), np.asarray(t))


def test_truncated_chamfer_by_hand():
    x = torch.tensor([[0.0, 0, 0], [3.0, 0, 0]])
    y = torch.tensor([[0.5, 0, 0]])
    # x→y: 0.25 and 6.25 m² (≥ 2 → 0): mean 0.125; y→x: 0.25: mean 0.25.
    for method in ("kdtree", "cdist"):
        assert float(truncated_chamfer(x, y, 2.0, method)) == pytest.approx(0.375)
    xg = x.clone().requires_grad_(True)
    truncated_chamfer(xg, y, 2.0, "kdtree").backward()
    # d/dx0 of (0.25/2 + 0.25): x0 is the nearest of y and y's nearest → 2·(x0 − y)·(1/2 + 1) = −1.5 on x.
    assert torch.allclose(xg.grad, torch.tensor([[-1.5, 0, 0], [0, 0, 0]]))


def test_kdtree_and_chunked_cdist_agree():
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(3000, 3, generator=g) * 10, torch.randn(2500, 3, generator=g) * 10
    assert torch.equal(nearest_index(q, r, "kdtree"), nearest_index(q, r, "cdist"))


def test_early_stopping_counts_steps_without_progress():
    stop = EarlyStopping(patience=3, min_delta=0.1)
    # best 1.0 → 0.95 is no progress (< 0.1), 0.85 is progress, then 3 steps without it.
    assert [stop.step(v) for v in (1.0, 0.95, 0.85, 0.8, 0.84, 0.9)] == [False, False, False, False, False, True]
    assert EarlyStopping(patience=2, min_delta=0).step(1.0) is False
    s = EarlyStopping(patience=5, min_delta=0)
    s.step(1.0)
    assert s.step(float("nan")) is True


def test_config_validation_and_preset():
    with pytest.raises(ValueError, match="two-frame method"):
        NSFPConfig(num_frames=3)
    model = deltaflow.load("nsfp", device="cpu")
    c = model.config
    assert (c.filter_size, c.layer_size, c.iterations, c.lr, c.early_patience) == (128, 8, 5000, 8e-3, 30)
    assert sum(p.numel() for p in model.parameters()) == 0


def small_pair(n=300, seed=0):
    rng = np.random.default_rng(seed)
    pc0 = rng.uniform([-5, -5, -2], [5, 5, 2], size=(n, 3)).astype(np.float32)
    pc1 = pc0 + np.float32([0.3, 0.0, 0.0])
    return [pc0, pc1], [np.eye(4), np.eye(4)]


def test_optimises_under_predict_and_inference_mode_seeded():
    frames, poses = small_pair()
    model = NSFP(NSFPConfig(iterations=5, progress=False, seed=3))
    a = model.predict(frames, poses)                      # predict() runs under torch.no_grad
    report = model.last_report[0]
    assert report["iterations"] == 5 and report["points"] == (300, 300) and np.isfinite(report["best_loss"])
    assert np.array_equal(model.predict(frames, poses), a)   # seeded: the same result again
    assert not np.array_equal(NSFP(NSFPConfig(iterations=5, progress=False, seed=4)).predict(frames, poses), a)
    with torch.inference_mode():                              # as Lightning validates
        out = model(frames_from_numpy(frames, poses, None, 2))
    assert np.allclose(out.flow_total.numpy(), a, atol=1e-6)
    assert out.extras["nsfp_iterations"].tolist() == [5]


def test_ground_and_out_of_range_points_get_ego_flow_only():
    frames, poses = small_pair()
    frames[0][:10] = [60.0, 0.0, 0.0]                   # outside ±51.2 m
    ground = [np.arange(300) % 7 == 0, np.zeros(300, bool)]
    model = NSFP(NSFPConfig(iterations=3, progress=False))
    with torch.no_grad():
        out = model(frames_from_numpy(frames, poses, ground, 2))
    excluded = ground[0].copy()
    excluded[:10] = True
    assert np.array_equal(out.in_range.numpy(), ~excluded)
    assert np.all(out.flow_residual.numpy()[excluded] == 0)
    assert optimisation_report(out)[0]["points"] == (int((~excluded).sum()), 300)


def rigid_copy_of_real_frame(ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P_t−1, its rigidly moved copy, the true flow): the real P_t−1 with ground removed, within 20 m, 2,048
    points, moved by a known ego-like motion (≈ 8 m/s, 10°/s)."""
    pc0 = ref["pc0"][~ref["is_ground0"]]
    pc0 = pc0[np.linalg.norm(pc0[:, :2], axis=1) < 20]
    pc0 = pc0[np.random.default_rng(0).choice(len(pc0), 2048, replace=False)]
    T = yaw(1.0, [0.8, 0.1, 0.02])
    pc1 = (pc0.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    return pc0, pc1, pc1.astype(np.float64) - pc0


def test_recovers_a_rigid_motion_of_the_real_frame(reference_frame):
    """A rigidly moved copy of the real P_t−1 (ground removed, within 20 m, 2,048 points)."""
    pc0, pc1, gt = rigid_copy_of_real_frame(reference_frame)
    model = NSFP(NSFPConfig(iterations=500, progress=False, point_cloud_range=(-30, -30, -5, 30, 30, 5)))
    flow = model.predict([pc0, pc1], [np.eye(4), np.eye(4)])
    epe = np.linalg.norm(flow - gt, axis=1)
    r = model.last_report[0]
    print(f"\nNSFP rigid copy: EPE {epe.mean():.4f} m (median {np.median(epe):.4f}, "
          f"|gt| {np.linalg.norm(gt, axis=1).mean():.3f} m), "
          f"{r['iterations']} iterations, {r['seconds']:.1f} s")
    assert epe.mean() < 0.05


def score_real_pair(ref, flow, radius: float):
    """(points scored, {"method": three-way of ``flow``, "ego": of ego-motion flow}) on the real pair's eval-mask
    points with |x|, |y| ≤ ``radius``."""
    near = (np.abs(ref["pc0"][:, :2]) <= radius).all(axis=1) & ref["eval_mask"]
    res = {}
    for name, pred in (("method", flow), ("ego", ref["pred_flow"])):
        ev = SceneFlowEvaluator(metrics=("threeway",))
        ev.add_frame(ref["pc0"], pred, ref["gt_flow"], ref["ego_motion_f64"], ref["category_index"],
                     ref["is_valid"], near)
        res[name] = ev.compute()["threeway"]
    return near, res


@pytest.mark.slow
def test_real_pair_three_way_epe_in_the_published_range(reference_frame):
    """The real AV2 pair, ground removed, |x|, |y| ≤ 10 m; the prior is fitted to 4,096 points per frame
    (≤ 300 iterations) and predicts every point. Published NSFP (AV2 test, SeFlow/ΔFlow tables):
    three-way 0.0685 m (FD 0.150, FS 0.030, BS 0.025)."""
    ref = reference_frame
    R = 10.0
    model = NSFP(NSFPConfig(iterations=300, max_points=4096, progress=False, point_cloud_range=(-R, -R, -3, R, R, 3)))
    flow = model.predict([ref["pc0"], ref["pc1"]], [ref["city_SE3_ego0"], ref["city_SE3_ego1"]],
                         [ref["is_ground0"], ref["is_ground1"]])
    near, res = score_real_pair(ref, flow, R)
    tw, r = res["method"], model.last_report[0]
    print(f"\nNSFP real pair (|x|,|y| ≤ {R:g} m, {int(near.sum())} points scored): three-way {tw['mean']:.4f} m "
          f"(FD {tw['FD']:.4f}, FS {tw['FS']:.4f}, BS {tw['BS']:.4f}); ego-motion only {res['ego']['mean']:.4f}; "
          f"{r['iterations']} iterations, {r['seconds']:.1f} s")
    assert 0.04 <= tw["mean"] <= 0.12
    assert tw["FD"] < 0.5 * res["ego"]["FD"]
