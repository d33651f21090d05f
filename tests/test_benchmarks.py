"""The GPU check stays runnable without a GPU: its sections on the CPU (tests/benchmarks mirror nothing
else: benchmarks print figures, these tests only keep the scripts working)."""
import sys

import pytest

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))


@pytest.fixture(scope="module")
def gpu_check(fixtures_dir):
    import gpu_check

    return gpu_check


def test_gpu_check_sections_run_on_cpu(gpu_check):
    import torch

    torch.manual_seed(0)
    parity = gpu_check.backend_parity("cpu")
    if "skipped" not in parity:
        assert parity["same_sites"] and parity["backbone_max_abs_diff"] <= 1e-5 and parity["flow_max_abs_diff"] <= 1e-5
    rows = {r["fixture"]: r for r in gpu_check.fixture_parity("cpu")}
    assert set(rows) == {"deltaflow_small_5f", "deltaflow_lb_small_5f", "flow4d_5f", "deflow_2f"}
    assert all(r["points_over_1e-4"] == 0 and r["max_abs_diff"] <= 1e-4 for r in rows.values())
    lat = gpu_check.latency("cpu", repeats=1)
    assert lat["median_ms_per_frame"] > 0
    mem = gpu_check.training_memory("cpu", (2,))
    assert mem["frames"][2]["peak_mb"] is None and mem["frames"][2]["step_s"] > 0


def test_waymo_pipeline_benchmark_runs_at_tiny_size(tmp_path):
    import waymo_pipeline

    res = waymo_pipeline.run("any", 3, "tiny", 0, tmp_path)
    assert res["max_flow_error_valid_m"] <= 1e-4 and res["valid_points"] > 1000
    assert res["category_mismatches"] == res["valid_mask_mismatches"] == res["ground_mask_mismatches_vs_reference_rule"] == 0


def test_sim_realism_sections_run_at_tiny_size(tmp_path, av2_sample):
    import sim_realism

    d = sim_realism.drift(0, 6, "tiny")
    assert d["distance_m"] > 1.0 and d["drift_pct"] >= 0.0 and d["sim_s_per_sweep"] > 0
    st = sim_realism.statistics([0], 3, "tiny", tmp_path)
    real, sim = st["real_av2"], st["simulated"]
    assert real["sweeps"] == 3 and 90_000 < real["points"] < 110_000          # the sample's three sweeps
    assert 0.0 < sim["ground_fraction"] < 1.0 and abs(sum(sim["range_hist"]) - 1.0) < 1e-9


def test_step_calibration_reads_the_batches_training_reads(simulated_training_data):
    """The training benchmarks fit their steps to the budget from timed steps: those must see the
    training run's batches, augmentation included (the height offset pushes points out of the range, so
    timing raw sweeps overstated the step time and left the budget partly unused)."""
    import numpy as np
    import train_synthetic

    from deltaflow.data.dataset import SceneFlowDataset

    cfg = train_synthetic.run_config(["data.val=null", "data.augment.height_offset_p=1.0",
                                      "data.augment.height_offset_range_m=[2.0,2.0]", "data.augment.flip_x_p=0.0",
                                      "data.augment.flip_y_p=0.0", "data.num_workers=0"])
    loader = train_synthetic.training_loader(cfg, simulated_training_data, seed=0)
    raw = SceneFlowDataset(simulated_training_data / "train", cfg.model.num_frames)
    assert loader.batch_size == cfg.data.batch_size and len(loader.dataset) == len(raw) > 0
    seen, plain = loader.dataset[0].frames[-1].points, raw[0].frames[-1].points
    np.testing.assert_allclose(seen[:, 2], plain[:, 2] + 2.0, atol=1e-5)
    np.testing.assert_array_equal(seen[:, :2], plain[:, :2])


def test_against_ratio_is_of_the_best_rounds_with_the_rounds_own_ratios_beside():
    from against import ratio

    r = ratio({"old": [2.0, 1.0, 4.0], "new": [1.0, 1.0, 2.0]})
    assert r["ratio_best"] == 1.0                      # best new 1.0 / best old 1.0
    assert r["ratio_median"] == 0.5                    # rounds: 0.5, 1.0, 0.5
    assert r["ratio_range"] == [0.5, 1.0]
    assert (r["old_s"], r["new_s"]) == (2.0, 1.0)      # medians


def _frame_evaluator(error_m: float, speed_m: float = 1.0):
    """One frame of 200 CAR points moving ``speed_m`` per frame (no ego motion), predicted with an error of
    ``error_m`` along y."""
    import numpy as np

    from deltaflow.categories import CATEGORY_TO_INDEX
    from deltaflow.metrics import SceneFlowEvaluator

    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (200, 3)).astype(np.float32)
    gt = np.tile(np.float32([speed_m, 0.0, 0.0]), (200, 1))
    pred = gt + np.float32([0.0, error_m, 0.0])
    ev = SceneFlowEvaluator()
    ev.add_frame(pts, pred, gt, np.eye(4), np.full(200, CATEGORY_TO_INDEX["REGULAR_VEHICLE"], np.uint8),
                 np.ones(200, bool))
    return ev


def test_paired_bootstrap_resamples_the_same_frames_for_both_models():
    """B halves A's error on every frame: every resampling of frames gives B / A − 1 = −50 %, however
    different the frames are; and the scoring helpers agree with one evaluator over all frames."""
    import train_synthetic

    errors = [0.1, 0.2, 0.4, 0.8]
    ev_a = [_frame_evaluator(e) for e in errors]
    ev_b = [_frame_evaluator(e / 2) for e in errors]
    lo, hi = train_synthetic.paired_bootstrap(ev_a, ev_b, rounds=50)
    assert abs(lo + 0.5) < 1e-6 and abs(hi + 0.5) < 1e-6
    # Mean Dynamic of one class = its mean EPE / mean speed: (0.1 + 0.2 + 0.4 + 0.8) / 4 / 1.0
    assert abs(train_synthetic.dynamic_mean(ev_a) - 0.375) < 1e-6
    summary = train_synthetic.summarise(ev_a, ["log0", "log0", "log1", "log1"], 0.0)
    assert summary["frames"] == 4 and abs(summary["dynamic_mean_per_log"]["log1"] - 0.6) < 1e-6


def test_frame_count_variants_set_num_frames_and_keep_the_named_ones():
    import train_synthetic

    assert train_synthetic.variant_overrides("frames_deltaflow_8f") == ["model.num_frames=8"]
    assert train_synthetic.variant_overrides("deltaflow_5f_deflow_loss") == ["model.num_frames=5",
                                                                             "train.loss.name=deflow"]


def test_preprocess_speed_amortises_the_poses_check():
    import preprocess_speed

    # 40 frames in 5 s of which the check took 1 s: 0.1 s per frame, + 1 s over 200 frames = 0.105 s.
    assert abs(preprocess_speed.amortised_rate(40, 5.0, 1.0, 200) - 1 / 0.105) < 1e-9
    assert preprocess_speed.amortised_rate(10, 1.0, 0.0, 150) == 10.0
    assert preprocess_speed.cli_args("bag", REPO, REPO)[:2] == ["rosbag", str(REPO / "bag")]


def test_same_outputs_finds_every_difference(tmp_path):
    import h5py
    import numpy as np
    import same_outputs

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        with h5py.File(tmp_path / name / "log.h5", "w") as h5:
            h5.attrs["pose_check"] = "ok"
            h5.attrs["ssl_label_seconds"] = 1.0 if name == "a" else 2.0    # timing: not compared
            g = h5.create_group("0")
            g["lidar"] = np.zeros((3, 3), np.float32)
            g["flow"] = np.array([0.0, -0.0 if name == "b" else 0.0])      # bitwise: −0.0 ≠ 0.0
    diffs, files, datasets = same_outputs.compare(tmp_path / "a", tmp_path / "b")
    assert (files, datasets) == (1, 2) and diffs == ["log.h5: /0/flow: values differ"]
    with h5py.File(tmp_path / "b" / "log.h5", "a") as h5:
        h5["0/flow"][...] = 0.0
        h5.attrs["pose_check"] = "FAILED"
        h5["0"].attrs["extra"] = 1
    diffs, _, _ = same_outputs.compare(tmp_path / "a", tmp_path / "b")
    assert diffs == ["log.h5: /: attribute pose_check: 'ok' vs 'FAILED'", "log.h5: /0: attribute extra only in B"]
