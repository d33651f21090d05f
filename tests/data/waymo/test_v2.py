"""The v2 Parquet layout: the official v2 component schemas accept our files, and they give what v1 gives."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.waymo.convert import convert_segment
from deltaflow.data.waymo.preprocess import list_segments, preprocess_waymo
from deltaflow.data.waymo.tfrecord import WaymoDataError
from deltaflow.data.waymo.v2 import ParquetSegment
from tests.data.waymo.conftest import NUM_FRAMES, official_parse_v2


def test_official_v2_schemas_accept_our_files_and_match_v1(any_segment, any_segment_v2, any_official, tmp_path):
    ctx = any_segment.log.log_id
    off = official_parse_v2(any_segment_v2, ctx, tmp_path / "v2.npz")   # the judge asserts every column's type
    assert int(off["num_frames"]) == NUM_FRAMES and len(off["components_checked"]) == 6
    for i in range(NUM_FRAMES):
        for k in ("timestamp_micros", "pose", "points", "velocity", "flow_class", "label_ids", "label_types"):
            assert np.array_equal(off[f"f{i}_{k}"], any_official[f"f{i}_{k}"]), (i, k)
        assert np.array_equal(off[f"f{i}_label_boxes"], any_official[f"f{i}_label_boxes"])


def test_v2_preprocess_equals_v1(any_segment, any_segment_v2, tmp_path):
    segs = list_segments(any_segment_v2)
    assert [s.name for s in segs] == [any_segment.log.log_id]
    summary = preprocess_waymo(any_segment_v2, tmp_path / "v2", progress=False)
    assert summary.ok and summary.frames == NUM_FRAMES
    convert_segment(any_segment.path, tmp_path / "v1.h5", maps_dir=any_segment.maps)
    with open_log(tmp_path / "v2" / f"{any_segment.log.log_id}.h5") as a, open_log(tmp_path / "v1.h5") as b:
        assert a.timestamps == b.timestamps and a.attrs["ground_method"] == b.attrs["ground_method"] == "map"
        assert a.attrs[schema.ATTR_SOURCE].startswith("waymo-open-v2:")
        for ts in a.timestamps:
            assert set(a.datasets(ts)) == set(b.datasets(ts))
            for name in a.datasets(ts):
                assert np.array_equal(a.read(ts, name), b.read(ts, name)), (ts, name)


def test_v2_missing_flow_or_component_is_one_line(any_segment, any_segment_v2, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(any_segment_v2, root)
    ctx = any_segment.log.log_id
    (root / "lidar_flow" / f"{ctx}.parquet").unlink()
    seg = ParquetSegment(root, ctx)
    with pytest.raises(WaymoDataError, match=r"no \[LiDARFlowComponent\] columns in any component folder.*v1\.4"):
        convert_segment(seg, tmp_path / "x.h5")
    shutil.copy(any_segment_v2 / "lidar_flow" / f"{ctx}.parquet", root / "lidar_flow")
    (root / "vehicle_pose" / f"{ctx}.parquet").unlink()
    with pytest.raises(WaymoDataError, match=r"vehicle_pose/.*\.parquet missing \(VehiclePoseComponent\)"):
        convert_segment(seg, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()
