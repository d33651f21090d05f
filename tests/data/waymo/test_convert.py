"""A simulated segment → our HDF5: flow = the simulator's analytic flow, categories, masks, ground, instances."""
from __future__ import annotations

import json

import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.waymo.convert import WaymoOptions, convert_segment
from deltaflow.geometry import transform_points
from deltaflow.sim.waymo_writer import WAYMO_TYPE_OF_CATEGORY, waymo_types
from tests.data.waymo.conftest import NUM_FRAMES
from tests.data.waymo.test_official import expected_class

AV2_OF_WAYMO = {1: "REGULAR_VEHICLE", 2: "PEDESTRIAN", 3: "SIGN", 4: "BICYCLIST"}


def expected_category(truth, i: int, from_class: bool = False) -> np.ndarray:
    """The AV2 category a point gets through Waymo: simulated category → Waymo type → the reader's table
    (``from_class``: from the flow class alone, so NONE where the release has no label, class −1)."""
    obj = truth.sweeps[i].object_id
    n = len(truth.scene.agents)
    lut = np.zeros(n + 1, dtype=np.uint8)
    for k, a in enumerate(truth.scene.agents):
        t = WAYMO_TYPE_OF_CATEGORY[a.category]
        lut[k + 1] = CATEGORY_TO_INDEX[AV2_OF_WAYMO[t]] if t else 0
    keep = (obj >= 1) & (obj <= n)
    if from_class:
        keep &= expected_class(truth, i) >= 0
    return np.where(keep, lut[np.clip(obj, 0, n)], 0)


def expected_valid(truth, i: int) -> np.ndarray:
    """Default labels: background is valid; a point of a labelled agent is valid when the agent has a
    point in the next frame (its labels there give its motion t → t+1)."""
    types = waymo_types(truth)
    obj = truth.sweeps[i].object_id
    typed = (obj >= 1) & (obj <= len(types)) & (types[np.clip(obj - 1, 0, len(types) - 1)] > 0)
    return ~typed | np.isin(obj, truth.sweeps[i + 1].object_id)


def reference_ground_rule(points_vehicle, pose, maps_dir, threshold=0.4):
    """The reference's raster test, written out: round(s·(R·xy + t)), |z − h| ≤ 0.4 or z < h."""
    heights = np.load(maps_dir / "ground_height.npy")
    se2 = json.loads((maps_dir / "se2.json").read_text())
    world = transform_points(pose, points_vehicle.astype(np.float64))
    ij = np.round((world[:, :2] @ np.array(se2["R"]).T + se2["t"]) * se2["s"]).astype(int)
    h = heights[ij[:, 1], ij[:, 0]]
    return (np.abs(world[:, 2] - h) <= threshold) | (world[:, 2] < h)


@pytest.fixture(scope="module")
def any_h5(any_segment, tmp_path_factory):
    out = tmp_path_factory.mktemp("h5") / "seg.h5"
    r = convert_segment(any_segment.path, out, maps_dir=any_segment.maps)
    assert r.frames == NUM_FRAMES and r.ground == "map"
    return out


def test_flow_equals_the_analytic_flow_on_every_valid_point(any_segment, any_h5, any_official):
    """Accelerating, turning agents: each box's motion t → t+1 is fitted to frame t+1's labels."""
    truth = any_segment.truth
    maps = any_segment.maps / any_segment.path.stem
    with open_log(any_h5) as r:
        assert r.timestamps == [int(t) // 1000 for t in truth.timestamps_ns]
        assert r.frame_interval_s == pytest.approx(0.1)
        worst, moving, first_frame_boxed = 0.0, 0, 0
        for i, ts in enumerate(r.timestamps):
            lidar = r.read(ts, schema.LIDAR)
            assert np.abs(lidar - truth.sweeps[i].points_ego).max() < 1e-4
            assert np.abs(lidar - any_official[f"f{i}_points"]).max() < 1e-5
            ground = r.read(ts, schema.GROUND_MASK)
            assert np.array_equal(ground, reference_ground_rule(any_official[f"f{i}_points"],
                                                                any_official[f"f{i}_pose"], maps))
            assert ground.mean() > 0.3 and np.all(ground[truth.sweeps[i].object_id == 0])
            if i == NUM_FRAMES - 1:
                assert not r.has(ts, schema.FLOW)
                continue
            a = truth.analytic_flow(i)
            valid = r.read(ts, schema.FLOW_IS_VALID)
            assert np.array_equal(valid, expected_valid(truth, i))                 # mask mismatches: 0
            err = np.linalg.norm(r.read(ts, schema.FLOW) - a["flow"], axis=1)[valid]
            worst = max(worst, float(err.max()))
            assert np.array_equal(r.read(ts, schema.FLOW_CATEGORY), expected_category(truth, i))  # category: 0
            ego = r.read(ts, schema.EGO_MOTION)
            assert np.allclose(ego, np.linalg.inv(truth.city_SE3_ego[i + 1]) @ truth.city_SE3_ego[i], atol=1e-12)
            dyn = np.linalg.norm(a["flow"] - (lidar @ ego[:3, :3].T + ego[:3, 3] - lidar), axis=1) > 0.05
            moving += int((dyn & valid).sum())
            if i == 0:
                first_frame_boxed = int((valid & (expected_class(truth, 0) == -1)).sum())
            # Instances: one id per labelled agent, the same across frames.
            inst = r.read(ts, schema.FLOW_INSTANCE)
            labelled = expected_category(truth, i) > 0
            pairs = set(zip(inst[labelled].tolist(), a["instance"][labelled].tolist()))
            assert len({p[0] for p in pairs}) == len({p[1] for p in pairs}) == len(pairs)
            assert 0 not in {p[0] for p in pairs} and np.all(inst[~labelled] == 0)
        assert worst <= 1e-4 and moving > 100 and first_frame_boxed > 50, (worst, moving, first_frame_boxed)


def test_velocity_labels_are_exact_for_straight_agents(straight_segment, tmp_path):
    """flow_from="velocity": frame t's own labels (motion t−1 → t) extrapolated; exact when that is also
    the motion t → t+1 (agents on straight lines at constant speed); the first frame's box points
    (class −1) are not valid."""
    out = tmp_path / "seg.h5"
    convert_segment(straight_segment.path, out, WaymoOptions(flow_from="velocity"), maps_dir=straight_segment.maps)
    truth = straight_segment.truth
    with open_log(out) as r:
        for i, ts in enumerate(r.timestamps[:-1]):
            valid = r.read(ts, schema.FLOW_IS_VALID)
            assert np.array_equal(valid, expected_class(truth, i) >= 0)
            assert np.array_equal(r.read(ts, schema.FLOW_CATEGORY), expected_category(truth, i, from_class=True))
            err = np.linalg.norm(r.read(ts, schema.FLOW) - truth.analytic_flow(i)["flow"], axis=1)
            assert err[valid].max() <= 1e-4
        assert (~r.read(r.timestamps[0], schema.FLOW_IS_VALID)).sum() > 50


def test_velocity_labels_of_accelerating_agents_differ_by_their_change_of_motion(any_segment, tmp_path):
    """flow_from="velocity" on accelerating, turning agents: static points stay exact, an agent's error is
    bounded by how much its motion changes between the intervals t−1 → t and t → t+1."""
    out = tmp_path / "seg.h5"
    convert_segment(any_segment.path, out, WaymoOptions(flow_from="velocity"), maps_dir=any_segment.maps)
    truth = any_segment.truth
    g = truth.scene.ground
    worst = 0.0
    with open_log(out) as r:
        for i, ts in enumerate(r.timestamps[:-1]):
            a = truth.analytic_flow(i)
            flow, valid = r.read(ts, schema.FLOW), r.read(ts, schema.FLOW_IS_VALID)
            err = np.linalg.norm(flow - a["flow"], axis=1)
            assert err[valid & (expected_class(truth, i) == 0)].max() < 1e-4
            if i == 0:
                continue
            for k in np.unique(a["instance"][valid & (a["instance"] > 0)]):
                ag = truth.scene.agents[k - 1]
                (c0, y0), (c1, y1), (c2, y2) = (ag.pose_at(g, truth.time_s(j)) for j in (i - 1, i, i + 1))
                change = np.linalg.norm((c2 - c1) - (c1 - c0))
                radius = np.linalg.norm(ag.annotation_lwh) / 2
                e = float(err[a["instance"] == k].max())
                assert e <= change + 2 * radius * abs(y2 - 2 * y1 + y0) + 1e-4
                worst = max(worst, e)
    assert worst > 1e-3   # the scene has agents whose motion changes: the default labels matter


def test_reference_arithmetic_and_linefit_without_a_map(straight_segment, tmp_path):
    out = tmp_path / "ref.h5"
    r = convert_segment(straight_segment.path, out, WaymoOptions(flow_from="reference"), maps_dir=None)
    assert r.ground.startswith(("linefit", "ransac"))
    truth = straight_segment.truth
    with open_log(out) as h:
        assert json.loads(h.attrs[schema.ATTR_GT_OPTIONS])["flow_from"] == "reference"
        assert h.attrs["ground_method"] in ("linefit", "ransac")
        ts = h.timestamps[1]
        err = np.linalg.norm(h.read(ts, schema.FLOW) - truth.analytic_flow(1)["flow"], axis=1)
        valid = h.read(ts, schema.FLOW_IS_VALID)
        # straight agents; v/10 is not rotated into frame t+1's axes: off by |v·Δt| × the ego's yaw change
        assert 1e-5 < err[valid].max() < 0.05
