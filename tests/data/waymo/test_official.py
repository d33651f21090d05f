"""The official ``waymo_open_dataset.dataset_pb2`` classes (in .venv-waymo) parse what the simulator writes,
and our reader gives what they give."""
from __future__ import annotations

import numpy as np

from deltaflow.data.waymo.frame import decode_frame
from deltaflow.data.waymo.tfrecord import read_records
from deltaflow.sim.waymo_writer import waymo_types
from tests.data.waymo.conftest import NUM_FRAMES


def expected_class(truth, i: int) -> np.ndarray:
    """Flow class the release defines for each point of truth sweep i."""
    types = waymo_types(truth)
    obj = truth.sweeps[i].object_id
    agent = (obj >= 1) & (obj <= len(types))
    cls = np.zeros(len(obj), dtype=np.int64)
    cls[agent] = types[obj[agent] - 1]
    if i == 0:
        cls[cls > 0] = -1
    return cls


def test_official_classes_parse_our_records(straight_segment, straight_official):
    off, truth, log = straight_official, straight_segment.truth, straight_segment.log
    unit = truth.units[0]
    assert int(off["num_frames"]) == NUM_FRAMES
    types = waymo_types(truth)
    for i in range(NUM_FRAMES):
        f = lambda k: off[f"f{i}_{k}"]  # noqa: E731
        assert str(f("context_name")) == log.log_id
        assert int(f("timestamp_micros")) == log.timestamps_ns[i] // 1000
        assert np.array_equal(f("pose"), log.city_SE3_ego[i])
        assert np.array_equal(f("beam_inclinations"), unit.elevations)
        assert np.array_equal(f("extrinsic"), unit.ego_SE3_sensor)
        assert f("range_image").shape == (32, 900, 4) and f("flow_image").shape == (32, 900, 4)
        # Points by the official formulas = the points the files are meant to hold (float32 pixel poses).
        assert np.abs(f("points") - truth.sweeps[i].points_ego).max() < 1e-4
        assert np.array_equal(f("flow_class").astype(np.int64), expected_class(truth, i))
        # Boxes: every agent of a Waymo type, its cuboid in the vehicle frame, and its TOP point count.
        poses, lwh = log.agent_boxes(i)
        typed = np.nonzero(types > 0)[0]
        assert list(f("label_ids")) == [log.scene.agents[k].track_uuid for k in typed]
        assert np.array_equal(f("label_types"), types[typed])
        assert set(f("label_type_names")) <= {"TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST", "TYPE_SIGN"}
        boxes = f("label_boxes")
        assert np.allclose(boxes[:, :3], poses[typed, :3, 3], atol=1e-9)
        assert np.allclose(boxes[:, 3:6], lwh[typed], atol=1e-12)
        counts = np.bincount(truth.sweeps[i].object_id, minlength=len(types) + 1)[1:]
        assert np.array_equal(f("label_num_top_points"), counts[typed])


def test_official_points_are_the_rays_snapped_to_their_pixels(straight_segment, straight_official):
    """Each simulated return is moved only along its column's azimuth: by at most range × half a column."""
    from deltaflow.sim.waymo_writer import assign_pixels

    log = straight_segment.log
    step = log.units[0].azimuth_step
    largest_share = 0.0
    for i in range(NUM_FRAMES):
        px = assign_pixels(log, log.sweeps[i])
        order = np.lexsort((px.cols, px.rows))
        raw = log.sweeps[i].points_ego[px.keep[order]].astype(np.float64)
        moved = np.linalg.norm(straight_official[f"f{i}_points"] - raw, axis=1)
        bound = px.ranges[order] * 0.5 * step + 1e-4
        assert (moved <= bound).all()
        largest_share = max(largest_share, float((moved / bound).max()))
    # The snap is real (each sweep's random azimuth phase decides how far; one sweep may sit near the grid).
    assert largest_share > 0.1


def test_official_velocity_is_the_world_motion_since_the_previous_frame(straight_segment, straight_official):
    """(vx, vy, vz)·Δt, rotated from the vehicle axes at t into the world, = the agent's centre displacement
    from t−1 to t (straight constant-velocity agents: the same for every point of the agent)."""
    truth, log = straight_segment.truth, straight_segment.log
    g = log.scene.ground
    checked = 0
    for i in range(1, NUM_FRAMES):
        v = straight_official[f"f{i}_velocity"].astype(np.float64)
        obj = truth.sweeps[i].object_id
        cls = straight_official[f"f{i}_flow_class"]
        for k in np.unique(obj[cls > 0]):
            a = log.scene.agents[k - 1]
            d_world = a.pose_at(g, log.time_s(i))[0] - a.pose_at(g, log.time_s(i - 1))[0]
            got = v[obj == k] * 0.1 @ log.city_SE3_ego[i][:3, :3].T
            assert np.abs(got - d_world).max() < 1e-5
            checked += 1
        assert np.all(v[cls == 0] == 0.0)
    assert checked > 5


def test_our_reader_gives_what_the_official_classes_give(straight_segment, straight_official):
    for i, data in enumerate(read_records(straight_segment.path)):
        f = decode_frame(data, f"record {i}")
        assert np.abs(f.points - straight_official[f"f{i}_points"]).max() < 1e-6
        assert np.array_equal(f.velocity, straight_official[f"f{i}_velocity"])
        assert np.array_equal(f.flow_class, straight_official[f"f{i}_flow_class"].astype(np.int8))
        assert np.array_equal(f.pose, straight_official[f"f{i}_pose"])
        assert [b.track_id for b in f.boxes] == list(straight_official[f"f{i}_label_ids"])
