"""Ground mask and GT flow on the real AV2 log against the official pipeline's arrays (reference_frame.npz)."""
from __future__ import annotations

import numpy as np
import pytest

from deltaflow.data.av2 import AV2Log, GTOptions, compute_flow_labels
from deltaflow.data.av2.convert import map_ground_mask as ground_mask
from deltaflow.data.av2.official_f32 import ego1_SE3_ego0_f32
from deltaflow.geometry import relative_pose


@pytest.fixture(scope="module")
def pair(real_log):
    log = AV2Log(real_log)
    t0, t1 = log.lidar_timestamps
    return log, log.read_sweep(t0), log.read_sweep(t1)


def labels(log, s0, s1, options):
    t0, t1 = s0.timestamp_ns, s1.timestamp_ns
    if options.arithmetic == "official":
        T = ego1_SE3_ego0_f32(*log.pose_qt(t0), *log.pose_qt(t1))
    else:
        T = relative_pose(log.city_SE3_ego(t1), log.city_SE3_ego(t0))
    tracks = {u: i + 1 for i, u in enumerate(log.track_uuids)}
    return compute_flow_labels(s0.points_ego, log.cuboids(t0), log.cuboids(t1), T, tracks, options,
                               log.city_SE3_ego(t0), log.city_SE3_ego(t1))


def test_sweeps_and_poses_match_official(pair, reference_frame):
    log, s0, s1 = pair
    assert np.array_equal(s0.points_ego, reference_frame["pc0"])
    assert np.array_equal(s1.points_ego, reference_frame["pc1"])
    assert np.array_equal(s0.offset_ns, reference_frame["offset_ns0"])
    np.testing.assert_allclose(log.city_SE3_ego(s0.timestamp_ns), reference_frame["city_SE3_ego0"], atol=1e-12)
    np.testing.assert_allclose(log.city_SE3_ego(s1.timestamp_ns), reference_frame["city_SE3_ego1"], atol=1e-12)
    assert list(log.track_uuids) == list(reference_frame["track_uuids"])


def test_ego_motion_official_float32_is_bit_exact(pair, reference_frame):
    log, s0, s1 = pair
    T32 = ego1_SE3_ego0_f32(*log.pose_qt(s0.timestamp_ns), *log.pose_qt(s1.timestamp_ns))
    assert T32.dtype == np.float32
    assert np.array_equal(T32, reference_frame["ego_motion"])
    T64 = relative_pose(log.city_SE3_ego(s1.timestamp_ns), log.city_SE3_ego(s0.timestamp_ns))
    np.testing.assert_allclose(T64, reference_frame["ego_motion_f64"], atol=1e-12)
    # The documented 0.82 mm translation gap between the two.
    gap = np.linalg.norm(T64[:3, 3] - reference_frame["ego_motion"][:3, 3].astype(np.float64))
    assert 0.7e-3 < gap < 0.9e-3


def test_ground_mask_equals_official_exactly(pair, reference_frame):
    log, s0, s1 = pair
    gm = log.ground_map()
    g0 = ground_mask(log, gm, s0.points_ego, s0.timestamp_ns, GTOptions())
    g1 = ground_mask(log, gm, s1.points_ego, s1.timestamp_ns, GTOptions())
    assert np.array_equal(g0, reference_frame["is_ground0"])
    assert np.array_equal(g1, reference_frame["is_ground1"])
    assert g0.sum() == 17374  # README count
    # The README's ground_height0 is the raster height under the float64 city coordinates; our
    # raster lookup reproduces it exactly (NaN outside the raster, 2,457 points).
    from deltaflow.geometry import transform_points

    pc_city = transform_points(log.city_SE3_ego(s0.timestamp_ns), s0.points_ego.astype(np.float64))
    h = gm.height_at(pc_city).astype(np.float32)
    np.testing.assert_array_equal(h, reference_frame["ground_height0"])
    assert np.isnan(h).sum() == 2457


def test_ground_mask_float64_differs_on_one_cell_boundary_point(pair, reference_frame):
    # Full float64 city coordinates put point 31058 on the other side of a raster-cell edge
    # (x cell coordinate 566.9999 vs 567.0003): the reason labels default to the official arithmetic.
    log, s0, _ = pair
    g = ground_mask(log, log.ground_map(), s0.points_ego, s0.timestamp_ns, GTOptions(arithmetic="float64"))
    assert np.flatnonzero(g != reference_frame["is_ground0"]).tolist() == [31058]


def test_gt_flow_equals_official(pair, reference_frame):
    log, s0, s1 = pair
    L = labels(log, s0, s1, GTOptions())
    assert np.abs(L.flow_total - reference_frame["gt_flow"]).max() <= 1e-4
    assert np.array_equal(L.is_valid, reference_frame["is_valid"])
    assert np.array_equal(L.category, reference_frame["category_index"])
    assert np.array_equal(L.instance, reference_frame["instance_id"])
    assert L.is_valid.sum() == 99220 and L.instance.dtype == np.int16
    # is_dynamic as av2 defines it: ‖flow − rigid‖ ≥ 0.05 m, 2,037 points.
    dyn = np.linalg.norm(L.flow_total - reference_frame["rigid_flow"], axis=1) >= 0.05
    assert np.array_equal(dyn, reference_frame["is_dynamic"]) and dyn.sum() == 2037


def test_keeping_empty_boxes_reproduces_the_bucketed_labels(pair, reference_frame):
    # The 2024 bucketed label script keeps boxes with num_interior_pts == 0; the av2 loader drops
    # them. Keeping them changes exactly 11 points: 9 validity and 2 categories.
    log, s0, s1 = pair
    opts = GTOptions(drop_empty_boxes=False, arithmetic="float64")
    L = labels(log, s0, s1, opts)
    assert np.array_equal(L.is_valid, reference_frame["is_valid_bucketed"])
    assert np.array_equal(L.category, reference_frame["category_index_bucketed"])
    official = labels(log, s0, s1, GTOptions())
    assert (L.is_valid != official.is_valid).sum() == 9
    assert (L.category != official.category).sum() == 2
    # Ego-compensated in the ego0 frame, its flow equals the bucketed GT (float64 ego motion).
    T = relative_pose(log.city_SE3_ego(s1.timestamp_ns), log.city_SE3_ego(s0.timestamp_ns))
    p = s0.points_ego.astype(np.float64)
    moved = p + L.flow_total
    comp = (moved - T[:3, 3]) @ T[:3, :3] - p
    assert np.abs(comp - reference_frame["gt_flow_bucketed"]).max() < 2e-5


def test_float64_labels_move_static_flow_by_under_a_millimetre(pair, reference_frame):
    log, s0, s1 = pair
    L = labels(log, s0, s1, GTOptions(arithmetic="float64"))
    static = reference_frame["category_index"] == 0
    err = np.linalg.norm(L.flow_total[static] - reference_frame["gt_flow"][static], axis=1)
    assert 0.5e-3 < err.max() < 0.85e-3  # SPEC §5: "up to 0.84 mm on the sample"
    assert np.array_equal(L.category, reference_frame["category_index"])


def test_labels_equal_the_av2_unit_test_expectations(pair, real_log):
    """A second official source: av2's own unit-test labels for sweep 0 (flow_labels.feather)."""
    import pyarrow.feather as feather

    log, s0, s1 = pair
    expected = feather.read_table(real_log / "flow_labels.feather")
    L = labels(log, s0, s1, GTOptions())
    flow = np.stack([expected.column(c).to_numpy() for c in ("flow_tx_m", "flow_ty_m", "flow_tz_m")], axis=1)
    assert np.abs(L.flow_total - flow).max() < 1e-5
    assert np.array_equal(L.category, expected.column("classes").to_numpy())
    g0 = ground_mask(log, log.ground_map(), s0.points_ego, s0.timestamp_ns, GTOptions())
    assert np.array_equal(g0, expected.column("is_ground_0").to_numpy())
