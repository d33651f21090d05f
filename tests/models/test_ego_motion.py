"""Ego-motion flow: exactly the ego flow (zero residual), on the real AV2 pair and the official figure."""
import numpy as np
import pytest
import torch

import deltaflow
from deltaflow.geometry import ego_flow, relative_pose
from deltaflow.metrics import SceneFlowEvaluator
from deltaflow.models.networks.ego_motion import EgoMotionConfig, EgoMotionFlow


def test_predicts_exactly_the_ego_flow_on_the_real_pair(reference_frame):
    ref = reference_frame
    model = deltaflow.load("ego-motion", device="cpu")
    assert isinstance(model, EgoMotionFlow) and sum(p.numel() for p in model.parameters()) == 0
    poses = [ref["city_SE3_ego0"], ref["city_SE3_ego1"]]
    flow = model.predict([ref["pc0"], ref["pc1"]], poses, [ref["is_ground0"], ref["is_ground1"]])
    ego64 = ego_flow(relative_pose(poses[1], poses[0]), ref["pc0"].astype(np.float64))
    assert flow.shape == ref["pc0"].shape and flow.dtype == np.float32
    assert np.abs(flow - ego64).max() < 1e-6            # float64 ego motion, float32 output
    # The official (float32) rigid flow differs by float32 rounding of the ego motion only (SPEC §5: ≤ 0.84 mm).
    assert np.abs(flow - ref["rigid_flow"]).max() < 1e-3
    ev = SceneFlowEvaluator(metrics=("threeway",))
    ev.add_frame(ref["pc0"], flow, ref["gt_flow"], ref["ego_motion_f64"], ref["category_index"],
                 ref["is_valid"], ref["eval_mask"])
    tw = ev.compute()["threeway"]
    print(f"\nego-motion flow on the AV2 sample pair: three-way {tw['mean']:.5f} m "
          f"(FD {tw['FD']:.5f}, FS {tw['FS']:.5f}, BS {tw['BS']:.5f})")
    # av2_sample/README.md (official tools, float32 rigid flow): 0.22665 (FD 0.67372, FS 0.006245, BS 0).
    # Our ego flow is float64, so background points are off the float32 GT by its rounding (≤ 0.84 mm).
    assert 0 < tw["BS"] < 0.00084
    assert tw["FD"] == pytest.approx(0.67372, abs=1e-3) and tw["FS"] == pytest.approx(0.006245, abs=1e-3)
    assert tw["mean"] == pytest.approx(0.22665, abs=5e-4)


def test_zero_residual_and_uses_the_last_two_frames():
    rng = np.random.default_rng(0)
    frames = [rng.normal(size=(n, 3)).astype(np.float32) for n in (50, 60, 70)]
    a = np.deg2rad(3.0)
    poses = [np.eye(4) for _ in range(3)]
    poses[1][:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    poses[1][:3, 3] = [1.0, 2.0, 0.0]
    model = EgoMotionFlow(EgoMotionConfig(num_frames=3))
    from deltaflow.models.base import frames_from_numpy

    out = model(frames_from_numpy(frames, poses, None, 3))
    expected = ego_flow(relative_pose(poses[2], poses[1]), frames[1].astype(np.float64))
    assert out.flow_total.shape == (60, 3)
    assert np.abs(out.flow_total.numpy() - expected).max() < 1e-6
    assert torch.count_nonzero(out.flow_residual) == 0 and not out.in_range.any()
    with pytest.raises(ValueError, match="num_frames must be ≥ 2"):
        EgoMotionConfig(num_frames=1)


def test_eval_command_scores_exactly_one_on_dynamic_normalized_epe(tmp_path):
    """`deltaflow eval --model ego-motion`: the bucket-normalized dynamic EPE of ego flow is 1 by definition."""
    import json

    from deltaflow.cli.main import main
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset

    simulate_dataset(tmp_path / "raw", num_logs=1, num_frames=4, seed=9, preset="tiny", progress=False)
    assert preprocess_av2(tmp_path / "raw", tmp_path / "data", progress=False).ok
    assert main(["eval", str(tmp_path / "data"), "--model", "ego-motion", "--device", "cpu", "--index", "flow",
                 "--out", str(tmp_path / "ev"), "--no-bucket-table"]) == 0
    dyn = json.loads((tmp_path / "ev" / "eval.json").read_text())["bucketed"]["dynamic"]
    assert dyn["mean"] == pytest.approx(1.0, abs=1e-6)
    assert all(dyn[c] == pytest.approx(1.0, abs=1e-6) for c in ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU"))
