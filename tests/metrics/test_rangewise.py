"""SSF's range-wise EPE (metrics/rangewise.py) on hand-computed frames, and through SceneFlowEvaluator."""
from __future__ import annotations

import math

import numpy as np
import pytest

from deltaflow.metrics.evaluator import SceneFlowEvaluator
from deltaflow.metrics.rangewise import RANGE_BUCKETS, range_bucket
from deltaflow.metrics.report import csv_rows, format_tables


def _frame(distances, gt_speed, err, ego=None):
    """Points on the x axis at ``distances``; ground truth moving along y at ``gt_speed`` m/frame; the
    prediction off by ``err`` m along z (so EPE = err exactly)."""
    n = len(distances)
    pts = np.zeros((n, 3))
    pts[:, 0] = distances
    gt = np.zeros((n, 3))
    gt[:, 1] = gt_speed
    pred = gt.copy()
    pred[:, 2] += err
    T = np.eye(4) if ego is None else ego
    egoflow = pts @ T[:3, :3].T + T[:3, 3] - pts
    return dict(points=pts, pred_flow=pred + egoflow, gt_flow=gt + egoflow, ego_motion=T,
                category=np.zeros(n, dtype=np.int64), is_valid=np.ones(n, dtype=bool))


def test_buckets_edges_are_half_open():
    assert RANGE_BUCKETS == ("0-35", "35-50", "50-75", "75-100", "100-inf")
    np.testing.assert_array_equal(range_bucket(np.array([0.0, 34.999, 35.0, 49.99, 50.0, 75.0, 99.9, 100.0, 1e4])),
                                  [0, 0, 1, 1, 2, 3, 3, 4, 4])


def test_hand_computed_two_frames():
    ev = SceneFlowEvaluator(metrics=("rangewise",))
    # frame 1: static points at 10 m (EPE 0.1) and 40 m (EPE 0.3); a dynamic one (2 m/s) at 60 m (EPE 0.5)
    ev.add_frame(**_frame([10.0, 40.0, 60.0], [0.0, 0.0, 0.2], [0.1, 0.3, 0.5]))
    # frame 2: static at 20 m (EPE 0.2) and 30 m (EPE 0.3), dynamic at 120 m (EPE 1.0);
    # 0.1 m/frame = 1 m/s is below the 1.4 m/s threshold: static (EPE 0.4 at 80 m)
    ev.add_frame(**_frame([20.0, 30.0, 120.0, 80.0], [0.0, 0.0, 0.3, 0.1], [0.2, 0.3, 1.0, 0.4]))
    r = ev.compute()["rangewise"]
    # count-weighted over frames: bucket 0-35 static = (0.1 + 0.2 + 0.3) / 3
    assert r["Static"]["0-35"] == pytest.approx(0.2, abs=1e-12)
    assert r["Static"]["35-50"] == pytest.approx(0.3, abs=1e-12)
    assert math.isnan(r["Static"]["50-75"])
    assert r["Static"]["75-100"] == pytest.approx(0.4, abs=1e-12)
    assert math.isnan(r["Static"]["100-inf"])
    assert r["Static"]["Mean"] == pytest.approx((0.2 + 0.3 + 0.4) / 3, abs=1e-12)
    assert r["Dynamic"]["50-75"] == pytest.approx(0.5, abs=1e-12)
    assert r["Dynamic"]["100-inf"] == pytest.approx(1.0, abs=1e-12)
    assert r["Dynamic"]["Mean"] == pytest.approx(0.75, abs=1e-12)
    assert r["count"]["Static"] == {"0-35": 3, "35-50": 1, "50-75": 0, "75-100": 1, "100-inf": 0}
    assert r["count"]["Dynamic"] == {"0-35": 0, "35-50": 0, "50-75": 1, "75-100": 0, "100-inf": 1}
    assert r["mean_distance"]["Static"]["0-35"] == pytest.approx(20.0)


def test_distance_is_3d_and_ego_motion_is_removed():
    # a point 30 m out and 20 m up is 36.06 m away: bucket 35-50 (the xy distance alone would say 0-35)
    T = np.eye(4)
    c, s = math.cos(0.05), math.sin(0.05)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [1.2, -0.3, 0.02]
    f = _frame([30.0], [0.0], [0.25], ego=T)
    f["points"][0, 2] = 20.0
    f["pred_flow"] = f["gt_flow"] + [0.0, 0.0, 0.25]
    for convention in ("with_ego", "ego_removed"):
        ev = SceneFlowEvaluator(flow_convention=convention, metrics=("threeway", "rangewise"))
        g = dict(f)
        if convention == "ego_removed":
            egoflow = f["points"] @ T[:3, :3].T + T[:3, 3] - f["points"]
            g["gt_flow"], g["pred_flow"] = f["gt_flow"] - egoflow, f["pred_flow"] - egoflow
        ev.add_frame(**g)
        r = ev.compute()["rangewise"]
        assert r["count"]["Static"]["35-50"] == 1, convention
        assert r["Static"]["35-50"] == pytest.approx(0.25, abs=1e-9)


def test_threshold_is_1_4_m_per_s_at_10_hz():
    ev = SceneFlowEvaluator(metrics=("rangewise",))
    # 0.14 m/frame · 10 = 1.4000000000000001 ≥ 1.4: dynamic (the reference's float arithmetic); 0.139 static
    ev.add_frame(**_frame([5.0, 5.0], [0.14, 0.139], [0.0, 0.0]))
    r = ev.compute()["rangewise"]
    assert r["count"]["Dynamic"]["0-35"] == 1 and r["count"]["Static"]["0-35"] == 1


def test_equals_per_frame_means_merged_with_count_weights():
    """The reference keeps per-frame means and merges them with np.average(count weights): the same figure."""
    rng = np.random.default_rng(3)
    ev = SceneFlowEvaluator(metrics=("threeway", "bucketed", "rangewise"))
    ref: dict = {}
    for _ in range(4):
        n = 500
        d = rng.uniform(0, 150, n)
        speed = rng.choice([0.0, 0.05, 0.3, 1.0], n)
        err = rng.uniform(0, 0.5, n)
        ev.add_frame(**_frame(d, speed, err))
        for motion, m in (("Dynamic", speed * 10 >= 1.4), ("Static", speed * 10 < 1.4)):
            for j, b in enumerate(RANGE_BUCKETS):
                sel = m & (range_bucket(d) == j)
                if sel.any():
                    epe, cnt = err[sel].mean(), int(sel.sum())
                    if (motion, b) in ref:
                        e0, c0 = ref[(motion, b)]
                        ref[(motion, b)] = (np.average([e0, epe], weights=[c0, cnt]), c0 + cnt)
                    else:
                        ref[(motion, b)] = (epe, cnt)
    r = ev.compute()["rangewise"]
    for (motion, b), (epe, cnt) in ref.items():
        assert r[motion][b] == pytest.approx(epe, rel=1e-12)
        assert r["count"][motion][b] == cnt


def test_tables_and_csv_show_it():
    ev = SceneFlowEvaluator()
    f = _frame([10.0, 60.0], [0.0, 0.2], [0.1, 0.5])
    f["category"] = np.array([0, 1])
    ev.add_frame(**f)
    res = ev.compute()
    text = format_tables(res)
    assert "Range-wise EPE (SSF" in text and "100-inf m" in text
    rows = [r for r in csv_rows(res) if r["metric"].startswith("rangewise")]
    assert {r["metric"] for r in rows} == {"rangewise_static", "rangewise_dynamic"}
    dyn = [r for r in rows if r["metric"] == "rangewise_dynamic" and r["bucket_low"] == 50.0][0]
    assert dyn["value"] == pytest.approx(0.5) and dyn["count"] == 1


def test_unknown_metric_is_refused():
    with pytest.raises(ValueError, match="rangewise"):
        SceneFlowEvaluator(metrics=("range",))
