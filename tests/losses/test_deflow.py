"""DeFlow motion-aware loss against hand-computed values (SPEC §3)."""
import math

import pytest
import torch

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.losses import LossConfig, build_loss
from deltaflow.losses.common import speed_class, supervised_points
from deltaflow.losses.deflow import deflow_loss_per_sample
from tests.losses.helpers import make_case

CAR = CATEGORY_TO_INDEX["REGULAR_VEHICLE"]


def test_speed_bucket_edges_are_inclusive_in_the_middle():
    v = torch.tensor([0.0, 0.39, 0.4, 1.0, 1.01, 30.0])
    assert speed_class(v).tolist() == [0, 0, 1, 1, 2, 2]


def _four_speeds(sample=0, ego=(0.0, 0.0, 0.0)):
    # frame interval 0.5 s: speeds 0.2, 0.4 (edge, middle bucket), 1.0 (edge, middle), 1.5 m/s
    return [
        dict(sample=sample, speed_x=0.1, err_y=0.1, ego=ego),
        dict(sample=sample, speed_x=0.2, err_y=0.2, ego=ego),
        dict(sample=sample, speed_x=0.5, err_y=0.5, ego=ego),
        dict(sample=sample, speed_x=0.75, err_y=0.75, ego=ego),
    ]


def test_deflow_buckets_use_the_frame_interval():
    pred, labels = make_case(_four_speeds(ego=(1.0, -2.0, 0.5)))
    pts = supervised_points(pred, labels, frame_interval_s=0.5)
    # buckets: {0.1}, {0.2, 0.5}, {0.75} → 0.1 + 0.35 + 0.75
    assert deflow_loss_per_sample(pts).item() == pytest.approx(1.2, abs=1e-6)
    # at 10 Hz every point is faster than 1 m/s: one bucket with mean 0.3875
    pts = supervised_points(pred, labels, frame_interval_s=0.1)
    assert deflow_loss_per_sample(pts).item() == pytest.approx(0.3875, abs=1e-6)


def test_deflow_ignores_invalid_and_unseen_points_and_empty_buckets_add_zero():
    pts_list = [
        dict(sample=0, speed_x=0.1, err_y=0.3),
        dict(sample=0, speed_x=0.1, err_y=0.5),
        dict(sample=0, speed_x=2.0, err_y=9.0, valid=False),     # invalid label
        dict(sample=0, speed_x=2.0, err_y=7.0, in_range=False),  # ground / out of range: not predicted
    ]
    pred, labels = make_case(pts_list)
    out = build_loss(LossConfig(name="deflow"))(pred, labels, 0.5)
    assert out.total.item() == pytest.approx(0.4, abs=1e-6)  # only the slow bucket: mean(0.3, 0.5)
    assert out.num_points == 2


def test_deflow_averages_over_samples_reference_sums():
    pts_list = _four_speeds(sample=0) + [dict(sample=1, speed_x=0.1, err_y=0.2)]
    pred, labels = make_case(pts_list)
    paper = build_loss(LossConfig(name="deflow"))(pred, labels, 0.5)
    assert paper.total.item() == pytest.approx((1.2 + 0.2) / 2, abs=1e-6)
    ref = build_loss(LossConfig(name="deflow", reference_variant=True))(pred, labels, 0.5)
    assert ref.total.item() == pytest.approx(1.2 + 0.2, abs=1e-6)


def test_reference_variant_ignores_flow_is_valid():
    pred, labels = make_case([dict(sample=0, speed_x=0.1, err_y=0.3), dict(sample=0, speed_x=0.1, err_y=0.5, valid=False)])
    assert build_loss(LossConfig(name="deflow"))(pred, labels, 0.5).total.item() == pytest.approx(0.3, abs=1e-6)
    ref = build_loss(LossConfig(name="deflow", reference_variant=True))(pred, labels, 0.5)
    assert ref.total.item() == pytest.approx(0.4, abs=1e-6)


def test_sample_without_points_counts_as_zero_in_the_mean():
    pred, labels = make_case([dict(sample=0, speed_x=0.1, err_y=0.3)], batch_size=2)
    assert build_loss(LossConfig(name="deflow"))(pred, labels, 0.5).total.item() == pytest.approx(0.15, abs=1e-6)


def test_gradient_reaches_the_residual_only_for_supervised_points():
    pred, labels = make_case([dict(sample=0, speed_x=0.1, err_y=0.3), dict(sample=0, speed_x=0.1, err_y=0.5, valid=False)])
    build_loss(LossConfig(name="deflow"))(pred, labels, 0.5).total.backward()
    g = pred.flow_residual.grad
    assert g[0].tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)  # d mean(e)/d r_y, one point
    assert g[1].abs().sum().item() == 0.0


def test_bad_inputs_name_the_problem():
    pred, labels = make_case([dict(sample=0, speed_x=0.1, err_y=0.3)])
    with pytest.raises(ValueError, match="frame_interval_s"):
        build_loss()(pred, labels, 0.0)
    labels.flow_total = labels.flow_total.repeat(2, 1)
    with pytest.raises(ValueError, match="labels.flow_total"):
        build_loss()(pred, labels, 0.1)


def test_no_supervised_point_gives_zero_not_nan():
    pred, labels = make_case([dict(sample=0, speed_x=0.1, err_y=0.3, valid=False, category=CAR, instance=1)])
    out = build_loss()(pred, labels, 0.1)
    assert out.total.item() == 0.0 and not math.isnan(out.total.item())
