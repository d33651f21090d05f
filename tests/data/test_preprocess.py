"""preprocess_av2 on the real sample: file contents, attributes, resume, shards, bad logs, a killed run."""
from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

from deltaflow.data import schema
from deltaflow.data.h5io import open_log
from deltaflow.data.preprocess import parse_shard, preprocess_av2
from tests.data.conftest import REAL_LOG, SINGLE_SWEEP_LOG, link_log

REPO = Path(__file__).resolve().parents[2]


def test_written_file_equals_official_arrays(preprocessed_real, reference_frame):
    with open_log(preprocessed_real / f"{REAL_LOG}.h5") as r:
        t0, t1 = (int(t) for t in reference_frame["timestamp_ns"])
        assert r.timestamps == [t0, t1]
        a = r.attrs
        assert a[schema.ATTR_SCHEMA_VERSION] == schema.SCHEMA_VERSION and a[schema.ATTR_FRAME] == "ego"
        assert a[schema.ATTR_UNITS] == "m" and a[schema.ATTR_FRAME_RATE] == 10.0
        assert json.loads(a[schema.ATTR_GT_OPTIONS])["arithmetic"] == "official"
        assert a[schema.ATTR_MEASURED_INTERVAL_S] == pytest.approx(0.100196)
        assert np.array_equal(r.read(t0, schema.LIDAR), reference_frame["pc0"])
        assert np.array_equal(r.read(t1, schema.LIDAR), reference_frame["pc1"])
        assert np.array_equal(r.read(t0, schema.GROUND_MASK), reference_frame["is_ground0"])
        assert np.array_equal(r.read(t1, schema.GROUND_MASK), reference_frame["is_ground1"])
        np.testing.assert_allclose(r.read(t0, schema.POSE), reference_frame["city_SE3_ego0"], atol=1e-12)
        assert np.abs(r.read(t0, schema.FLOW) - reference_frame["gt_flow"]).max() <= 1e-4
        assert np.array_equal(r.read(t0, schema.FLOW_IS_VALID), reference_frame["is_valid"])
        assert np.array_equal(r.read(t0, schema.FLOW_CATEGORY), reference_frame["category_index"])
        assert np.array_equal(r.read(t0, schema.FLOW_INSTANCE), reference_frame["instance_id"])
        np.testing.assert_allclose(r.read(t0, schema.EGO_MOTION), reference_frame["ego_motion_f64"], atol=1e-12)
        assert np.array_equal(r.read(t0, schema.LIDAR_ID), (reference_frame["laser_number0"] >= 32).astype(np.uint8))
        np.testing.assert_allclose(r.read(t0, schema.LIDAR_DT), reference_frame["offset_ns0"] / 1e9, rtol=1e-6)
        # The last sweep has no successor: no labels.
        assert schema.FLOW not in r.datasets(t1) and schema.EGO_MOTION not in r.datasets(t1)
        dtypes = {n: r.read(t0, n).dtype for n in r.datasets(t0)}
    assert dtypes[schema.FLOW_CATEGORY] == np.uint8 and dtypes[schema.FLOW_INSTANCE] == np.int16
    assert dtypes[schema.LIDAR] == np.float32 and dtypes[schema.POSE] == np.float64
    with open(preprocessed_real / schema.INDEX_FLOW, "rb") as fh:
        assert pickle.load(fh) == [[REAL_LOG, str(reference_frame["timestamp_ns"][0])]]
    with open(preprocessed_real / schema.INDEX_ALL, "rb") as fh:
        assert len(pickle.load(fh)) == 2


def test_resume_skips_complete_logs_and_redoes_changed_ones(tmp_path, av2_val):
    raw = tmp_path / "raw"
    link_log(av2_val / REAL_LOG, raw / REAL_LOG)
    out = tmp_path / "out"
    s1 = preprocess_av2(raw, out, progress=False)
    assert s1.logs_written == [REAL_LOG] and s1.frames == 2 and s1.points == 99229 + 99466
    mtime = (out / f"{REAL_LOG}.h5").stat().st_mtime_ns
    s2 = preprocess_av2(raw, out, progress=False)
    assert s2.logs_skipped == [REAL_LOG] and s2.frames == 0
    assert (out / f"{REAL_LOG}.h5").stat().st_mtime_ns == mtime
    from deltaflow.data.av2 import GTOptions

    s3 = preprocess_av2(raw, out, progress=False, options=GTOptions(arithmetic="float64"))
    assert s3.logs_written == [REAL_LOG]  # other GT options → not the same file


def test_shards_partition_the_logs(tmp_path, av2_val):
    raw = tmp_path / "raw"
    names = [f"log{i}" for i in range(3)]
    for n in names:
        link_log(av2_val / REAL_LOG, raw / n)
    out = tmp_path / "out"
    a = preprocess_av2(raw, out, shard=(0, 2), progress=False)
    b = preprocess_av2(raw, out, shard=(1, 2), progress=False)
    assert a.logs_written == ["log0", "log2"] and b.logs_written == ["log1"]
    assert parse_shard("3/8") == (3, 8)
    for bad in ("8/8", "1-2", "0/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


def _broken_logs(raw: Path, av2_val: Path) -> dict[str, str]:
    """Copies of the real log, each broken in one way → the expected error text."""
    expected = {}
    d = link_log(av2_val / REAL_LOG, raw / "missing_pose_file")
    (d / "city_SE3_egovehicle.feather").unlink()
    expected[d.name] = r"missing ego pose file .*city_SE3_egovehicle.feather"

    d = link_log(av2_val / REAL_LOG, raw / "missing_column")
    lidar = sorted((d / "sensors" / "lidar").iterdir())[1]
    t = feather.read_table(lidar)
    lidar.unlink()
    feather.write_feather(t.drop(["z"]), lidar)
    expected[d.name] = rf"{lidar.name} lacks column\(s\) z"

    d = link_log(av2_val / REAL_LOG, raw / "empty_sweep")
    lidar = sorted((d / "sensors" / "lidar").iterdir())[0]
    t = feather.read_table(lidar)
    lidar.unlink()
    feather.write_feather(t.slice(0, 0), lidar)
    expected[d.name] = rf"sweep {lidar.stem} .* has no points"

    d = link_log(av2_val / REAL_LOG, raw / "bad_map")
    npy = next((d / "map").glob("*ground_height*.npy"))
    npy.unlink()
    npy.write_bytes(b"\x93NUMPY garbage")
    expected[d.name] = rf"cannot read ground-height raster .*{npy.name}"

    d = link_log(av2_val / REAL_LOG, raw / "no_annotations")
    (d / "annotations.feather").unlink()
    expected[d.name] = r"missing annotations file .*--allow-missing-annotations"

    d = link_log(av2_val / REAL_LOG, raw / "bad_category")
    ann = d / "annotations.feather"
    t = feather.read_table(ann)
    ann.unlink()
    cats = t.column("category").to_pylist()
    cats[0] = "FLYING_SAUCER"
    feather.write_feather(t.set_column(t.column_names.index("category"), "category", pa.array(cats)), ann)
    expected[d.name] = r"annotations.feather column category has unknown AV2 categories FLYING_SAUCER"

    link_log(av2_val / SINGLE_SWEEP_LOG, raw / SINGLE_SWEEP_LOG)
    expected[SINGLE_SWEEP_LOG] = r"single sweep .*315973157959879000.feather"
    return expected


def test_bad_logs_fail_clearly_and_the_others_are_processed(tmp_path, av2_val):
    raw = tmp_path / "raw"
    expected = _broken_logs(raw, av2_val)
    link_log(av2_val / REAL_LOG, raw / REAL_LOG)
    out = tmp_path / "out"
    s = preprocess_av2(raw, out, progress=False)
    assert s.logs_written == [REAL_LOG]
    assert sorted(s.logs_failed) == sorted(expected)
    for log_id, pattern in expected.items():
        assert log_id in s.logs_failed[log_id]
        assert __import__("re").search(pattern, s.logs_failed[log_id]), s.logs_failed[log_id]
    # No partial output: only the good log's file and the index pickles.
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"{REAL_LOG}.h5", schema.INDEX_ALL, schema.INDEX_FLOW, schema.INDEX_EVAL])


def test_missing_annotations_allowed_means_no_objects(tmp_path, av2_val, reference_frame):
    from deltaflow.data.av2 import GTOptions

    raw = tmp_path / "raw"
    d = link_log(av2_val / REAL_LOG, raw / REAL_LOG)
    (d / "annotations.feather").unlink()
    s = preprocess_av2(raw, tmp_path / "out", progress=False, options=GTOptions(allow_missing_annotations=True))
    assert s.ok
    with open_log(tmp_path / "out" / f"{REAL_LOG}.h5") as r:
        ts = r.timestamps[0]
        flow = r.read(ts, schema.FLOW)
        assert r.read(ts, schema.FLOW_IS_VALID).all() and not r.read(ts, schema.FLOW_CATEGORY).any()
    # Every point static: the flow equals the official ego-motion flow on background points.
    bg = reference_frame["category_index"] == 0
    assert np.abs(flow[bg] - reference_frame["gt_flow"][bg]).max() <= 1e-6


def _file_contents(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as h5:
        out["attrs"] = {k: np.asarray(h5.attrs[k]).tolist() if np.ndim(h5.attrs[k]) else h5.attrs[k] for k in h5.attrs}
        for g in h5:
            for name in h5[g]:
                out[(g, name)] = h5[g][name][()].tobytes()
    return out


@pytest.mark.slow
def test_killed_run_leaves_no_complete_looking_file_and_rerun_is_identical(tmp_path, av2_val):
    raw = tmp_path / "raw"
    names = [f"log{i:02d}" for i in range(5)]
    for n in names:
        link_log(av2_val / REAL_LOG, raw / n)
    clean = tmp_path / "clean"
    assert preprocess_av2(raw, clean, progress=False, write_index=False).ok
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "deltaflow.cli.main", "preprocess", "av2", str(raw), str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # Kill while a log is being written: at least one log done and a temp file present.
        deadline = time.time() + 60
        while time.time() < deadline:
            files = list(out.glob("*.h5")) if out.exists() else []
            temps = list(out.glob(".*.tmp-*")) if out.exists() else []
            if files and temps:
                break
            if proc.poll() is not None:
                pytest.fail("preprocessing finished before it could be killed")
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    done = sorted(p.stem for p in out.glob("*.h5"))
    assert 1 <= len(done) < len(names)
    for p in out.glob("*.h5"):  # whatever looks like a result is complete
        with open_log(p) as r:
            assert bool(r.attrs[schema.ATTR_COMPLETE])
    assert list(out.glob(".*.tmp-*")), "the killed write left its temp file"
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(done)} already complete" in rerun.stdout
    assert not list(out.glob(".*.tmp-*"))
    for n in names:
        assert _file_contents(out / f"{n}.h5") == _file_contents(clean / f"{n}.h5")


def test_log_without_calibration_is_fine(tmp_path, av2_val, preprocessed_real):
    # Points are already in the ego frame: calibration is optional (adcf7d18 has none either).
    raw = tmp_path / "raw"
    d = link_log(av2_val / REAL_LOG, raw / REAL_LOG)
    for f in (d / "calibration").iterdir():
        f.unlink()
    (d / "calibration").rmdir()
    assert preprocess_av2(raw, tmp_path / "out", progress=False).ok
    a, b = _file_contents(tmp_path / "out" / f"{REAL_LOG}.h5"), _file_contents(preprocessed_real / f"{REAL_LOG}.h5")
    # the same file but for the up LiDAR's position, which only the calibration tells
    assert schema.ATTR_SENSOR_ORIGIN not in a["attrs"]
    assert np.allclose(b["attrs"].pop(schema.ATTR_SENSOR_ORIGIN), [1.35018, 0.0, 1.64042], atol=1e-4)
    assert a == b
