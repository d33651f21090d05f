"""HDF5 writer/reader: bit-identical round trip, reference layout, corrupt/incomplete files, adding datasets."""
from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from deltaflow.data import schema
from deltaflow.atomic_write import temp_path_for
from deltaflow.data.h5io import H5FormatError, LogWriter, add_datasets, open_log


def _frames(rng, n=3):
    out = {}
    for i in range(n):
        k = int(rng.integers(50, 80))
        out[1000 + 100 * i] = {
            schema.LIDAR: rng.normal(size=(k, 3)).astype(np.float32),
            schema.GROUND_MASK: rng.random(k) < 0.3,
            schema.POSE: np.eye(4) + rng.normal(scale=1e-3, size=(4, 4)),
            schema.FLOW: rng.normal(size=(k, 3)).astype(np.float32),
            schema.FLOW_CATEGORY: rng.integers(0, 31, k).astype(np.uint8),
            schema.FLOW_INSTANCE: rng.integers(0, 300, k).astype(np.int16),
        }
    return out


ATTRS = {schema.ATTR_SCHEMA_VERSION: schema.SCHEMA_VERSION, schema.ATTR_FRAME: "ego", schema.ATTR_UNITS: "m",
         schema.ATTR_FRAME_RATE: 20.0}


def test_round_trip_is_bit_identical(tmp_path):
    frames = _frames(np.random.default_rng(0))
    path = tmp_path / "log.h5"
    with LogWriter(path, ATTRS) as w:
        for ts, arrays in frames.items():
            w.add_frame(ts, arrays)
    assert not temp_path_for(path).exists()
    with open_log(path) as r:
        assert r.timestamps == sorted(frames)
        assert r.frame_interval_s == pytest.approx(0.05)
        assert bool(r.attrs[schema.ATTR_COMPLETE]) and not r.is_reference_layout
        for ts, arrays in frames.items():
            assert r.datasets(ts) == sorted(arrays)
            for name, arr in arrays.items():
                got = r.read(ts, name)
                assert got.dtype == arr.dtype and got.shape == arr.shape
                assert got.tobytes() == arr.tobytes()


def test_timestamps_sort_numerically(tmp_path):
    path = tmp_path / "log.h5"
    with LogWriter(path, ATTRS) as w:
        for ts in (10, 9, 100, 11):
            w.add_frame(ts, {schema.LIDAR: np.zeros((1, 3), np.float32)})
    with open_log(path) as r:
        assert r.timestamps == [9, 10, 11, 100]


def test_failed_write_leaves_nothing(tmp_path):
    path = tmp_path / "log.h5"
    with pytest.raises(RuntimeError):
        with LogWriter(path, ATTRS) as w:
            w.add_frame(1, {schema.LIDAR: np.zeros((2, 3), np.float32)})
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_incomplete_file_is_refused(tmp_path):
    # What a killed writer leaves (before the rename): complete = False.
    path = tmp_path / "log.h5"
    with h5py.File(path, "w") as h5:
        h5.attrs.update(ATTRS)
        h5.attrs[schema.ATTR_COMPLETE] = False
        h5.create_group("1")
    with pytest.raises(H5FormatError, match=r"log\.h5.*incomplete"):
        open_log(path)


def test_truncated_and_garbage_files_name_the_file(tmp_path):
    path = tmp_path / "log.h5"
    with LogWriter(path, ATTRS) as w:
        for ts, arrays in _frames(np.random.default_rng(1)).items():
            w.add_frame(ts, arrays)
    data = path.read_bytes()
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(H5FormatError, match="trunc.h5"):
        with open_log(trunc) as r:
            for ts in r.timestamps:
                r.read_frame(ts)
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(H5FormatError, match="garbage.h5.*not a readable HDF5"):
        open_log(garbage)
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        open_log(tmp_path / "missing.h5")


def test_reference_layout_file_reads_and_converts(tmp_path):
    """A file as the reference writes it: no attributes, AV2 points in the up-LiDAR frame."""
    rng = np.random.default_rng(2)
    ego_SE3_lidar = np.eye(4)
    ego_SE3_lidar[:3, 3] = [1.35, 0.0, 1.64]   # up lidar above the rear axle (AV2-like)
    pts_ego = rng.normal(size=(40, 3)).astype(np.float32)
    flow_ego = rng.normal(size=(40, 3)).astype(np.float32)
    path = tmp_path / "ref.h5"
    with h5py.File(path, "w") as h5:
        for ts in ("315966265360032000", "315966265259836000"):
            g = h5.create_group(ts)
            g.create_dataset("lidar", data=pts_ego - ego_SE3_lidar[:3, 3].astype(np.float32))
            g.create_dataset("ground_mask", data=np.zeros(40, bool))
            g.create_dataset("pose", data=np.eye(4))
            g.create_dataset("flow", data=flow_ego)
    with pytest.warns(UserWarning, match="up-LiDAR"):
        r = open_log(path)
    with r:
        assert r.is_reference_layout and r.frame_interval_s == 0.1
        assert r.timestamps == [315966265259836000, 315966265360032000]
        assert r.read(r.timestamps[0], "lidar").dtype == np.float32
    with open_log(path, ego_SE3_lidar=ego_SE3_lidar) as r:
        np.testing.assert_allclose(r.read(r.timestamps[0], "lidar"), pts_ego, atol=1e-6)
        np.testing.assert_array_equal(r.read(r.timestamps[0], "flow"), flow_ego)  # translation only: unchanged


def test_add_datasets_to_a_complete_file(tmp_path):
    frames = _frames(np.random.default_rng(3), n=2)
    path = tmp_path / "log.h5"
    with LogWriter(path, ATTRS) as w:
        for ts, arrays in frames.items():
            w.add_frame(ts, arrays)
    preds = {ts: {"deltaflow_pred": a[schema.FLOW] * 2} for ts, a in frames.items()}
    add_datasets(path, preds)
    with open_log(path) as r:
        for ts in frames:
            assert "deltaflow_pred" in r.datasets(ts)
            assert np.array_equal(r.read(ts, "deltaflow_pred"), preds[ts]["deltaflow_pred"])
            assert np.array_equal(r.read(ts, schema.LIDAR), frames[ts][schema.LIDAR])
    with pytest.raises(H5FormatError, match="already has dataset 'deltaflow_pred'"):
        add_datasets(path, preds)
    with pytest.raises(H5FormatError, match="no frame"):
        add_datasets(path, {42: {"x": np.zeros(1)}})
    assert sorted(os.listdir(tmp_path)) == ["log.h5"]  # no temp file left behind
