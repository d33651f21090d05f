"""Moving-object IoU and static EPE (deltaflow/metrics/moving.py) on hand-computed frames."""
from __future__ import annotations

import numpy as np
import pytest

from deltaflow.metrics.evaluator import SceneFlowEvaluator


def _frame(ego_x: float = 0.0):
    """5 points: 0, 1 moving (no flow label), 2, 3 static, 4 unlabelled. Predicted residual speeds
    0.1, 0.0, 0.06, 0.0, 1.0 m per frame; the sensor moves ego_x along x."""
    points = np.array([[5.0, 0, 0], [6, 1, 0], [7, 2, 0], [8, 3, 0], [9, 4, 0]])
    T = np.eye(4)
    T[0, 3] = ego_x
    ego = np.tile([ego_x, 0.0, 0.0], (5, 1))
    residual = np.array([[0.1, 0, 0], [0, 0, 0], [0, 0.06, 0], [0, 0, 0], [1.0, 0, 0]])
    moving = np.array([True, True, False, False, False])
    valid = np.array([False, False, True, True, False])
    return points, ego + residual, ego.copy(), T, moving, valid


@pytest.mark.parametrize("ego_x", [0.0, -0.8])
def test_iou_precision_recall_and_static_epe(ego_x):
    points, pred, gt, T, moving, valid = _frame(ego_x)
    ev = SceneFlowEvaluator()
    ev.add_frame(points, pred, gt, T, np.zeros(5, np.uint8), valid, gt_moving=moving)
    m = ev.compute()["moving"]
    # TP: point 0; FN: point 1; FP: point 2 (0.06 ≥ 0.05); TN: point 3; point 4 unlabelled: not scored.
    assert (m["TP"], m["FN"], m["FP"], m["TN"]) == (1, 1, 1, 1)
    assert m["IoU"] == pytest.approx(1 / 3) and m["precision"] == pytest.approx(0.5) and m["recall"] == pytest.approx(0.5)
    assert m["static_EPE"] == pytest.approx(0.03)          # (0.06 + 0) / 2
    assert m["moving_points"] == 2 and m["static_points"] == 2


def test_counts_add_over_frames_and_the_mask_applies():
    points, pred, gt, T, moving, valid = _frame()
    ev = SceneFlowEvaluator()
    ev.add_frame(points, pred, gt, T, np.zeros(5, np.uint8), valid, gt_moving=moving)
    ev.add_frame(points, pred, gt, T, np.zeros(5, np.uint8), valid, np.array([1, 0, 0, 1, 1], bool), gt_moving=moving)
    m = ev.compute()["moving"]
    assert (m["TP"], m["FN"], m["FP"], m["TN"]) == (2, 1, 1, 2) and m["IoU"] == pytest.approx(0.5)
    assert m["frames"] == 2 and m["static_EPE"] == pytest.approx(0.06 / 3)


def test_no_moving_figures_without_moving_labels():
    points, pred, gt, T, _, valid = _frame()
    ev = SceneFlowEvaluator()
    ev.add_frame(points, pred, gt, T, np.zeros(5, np.uint8), np.ones(5, bool))
    assert "moving" not in ev.compute()
    with pytest.raises(ValueError, match="gt_moving must be boolean"):
        ev.add_frame(points, pred, gt, T, np.zeros(5, np.uint8), valid, gt_moving=np.zeros(5))
