"""Messy AV2 logs (copies of a small simulated log, broken on purpose): duplicated or missing pose rows,
duplicated, too-close or missing sweeps (gaps → segments), implausible points; every failure is one
line naming the file, the timestamp and the field, and leaves no complete-looking output."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pytest

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.data.av2.convert import convert_log
from deltaflow.data.av2.log import AV2LogError
from deltaflow.data.dataset import SceneFlowDataset
from deltaflow.data.h5io import open_log
from deltaflow.data.index import build_index
from deltaflow.data.preprocess import preprocess_av2

NUM_SWEEPS = 6
INDEX_FILES = sorted([schema.INDEX_ALL, schema.INDEX_FLOW, schema.INDEX_EVAL])


@pytest.fixture(scope="session")
def sim_raw(tmp_path_factory) -> Path:
    """A tiny simulated raw log (6 sweeps, 100 ms apart): the good log every test breaks a copy of."""
    from deltaflow.sim import simulate_dataset

    root = tmp_path_factory.mktemp("sim")
    return simulate_dataset(root / "raw", num_logs=1, num_frames=NUM_SWEEPS, seed=0, preset="tiny",
                            progress=False)[0]


@pytest.fixture(scope="session")
def sim_out(tmp_path_factory, sim_raw) -> Path:
    """The good log preprocessed: the labels a broken copy must still reproduce where it is not broken."""
    out = tmp_path_factory.mktemp("sim_out")
    assert preprocess_av2(sim_raw.parent, out, progress=False).ok
    return out / f"{sim_raw.name}.h5"


def _copy(sim_raw: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(sim_raw, tmp_path / "raw" / sim_raw.name))


def _stamps(log: Path) -> list[int]:
    return sorted(int(p.stem) for p in (log / "sensors" / "lidar").glob("*.feather"))


def _poses(log: Path) -> pa.Table:
    return feather.read_table(log / "city_SE3_egovehicle.feather")


def _write_poses(log: Path, table: pa.Table) -> None:
    feather.write_feather(table, log / "city_SE3_egovehicle.feather")


def _fail(raw_log: Path, tmp_path: Path) -> str:
    """Preprocess the folder of ``raw_log``: it must fail; returns its one-line error, after checking that
    nothing but the (empty) index files is left in the output folder."""
    out = tmp_path / "out"
    summary = preprocess_av2(raw_log.parent, out, progress=False)
    assert not summary.ok and list(summary.logs_failed) == [raw_log.name]
    msg = summary.logs_failed[raw_log.name]
    assert "\n" not in msg and raw_log.name in msg
    assert sorted(p.name for p in out.iterdir()) == INDEX_FILES
    return msg


def _frames(path: Path) -> dict:
    with open_log(path) as r:
        return {ts: {n: r.read(ts, n) for n in r.datasets(ts)} for ts in r.timestamps}


# --- poses --------------------------------------------------------------------------------------
def test_identical_duplicated_pose_rows_are_merged(sim_raw, sim_out, tmp_path):
    log = _copy(sim_raw, tmp_path)
    t = _poses(log)
    _write_poses(log, pa.concat_tables([t, t.slice(2, 1), t.slice(4, 1)]))
    assert preprocess_av2(log.parent, tmp_path / "out", progress=False).ok
    got, want = _frames(tmp_path / "out" / f"{log.name}.h5"), _frames(sim_out)
    assert got.keys() == want.keys()
    for ts in want:
        assert {n: a.tobytes() for n, a in got[ts].items()} == {n: a.tobytes() for n, a in want[ts].items()}


def test_conflicting_duplicated_pose_rows_name_the_timestamp_file_and_columns(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    t = _poses(log)
    row = t.slice(2, 1).to_pydict()
    row["tx_m"] = [row["tx_m"][0] + 2.0]
    _write_poses(log, pa.concat_tables([t, pa.table(row, schema=t.schema)]))
    msg = _fail(log, tmp_path)
    ts = t.column("timestamp_ns")[2].as_py()
    assert f"city_SE3_egovehicle.feather: timestamp {ts} has two different poses" in msg
    assert f"rows 2 and {t.num_rows} differ in tx_m)" in msg


def test_sweep_without_a_pose_is_an_error_naming_the_sweep(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    t = _poses(log)
    ts = _stamps(log)[3]
    _write_poses(log, t.filter(pc.not_equal(t.column("timestamp_ns"), ts)))
    msg = _fail(log, tmp_path)
    assert f"city_SE3_egovehicle.feather has no pose for 1 of {NUM_SWEEPS} sweeps: {ts}" in msg


def test_non_unit_quaternion_is_an_error(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    t = _poses(log)
    qw = t.column("qw").to_pylist()
    qw[1] = 0.0
    _write_poses(log, t.set_column(t.column_names.index("qw"), "qw", pa.array(qw)))
    msg = _fail(log, tmp_path)
    assert f"timestamp {t.column('timestamp_ns')[1].as_py()}: quaternion qw, qx, qy, qz has norm" in msg


def test_cli_conflicting_pose_rows_exit_1_with_a_failed_line(sim_raw, tmp_path, capsys):
    log = _copy(sim_raw, tmp_path)
    t = _poses(log)
    row = t.slice(0, 1).to_pydict()
    row["tz_m"] = [row["tz_m"][0] + 0.5]
    _write_poses(log, pa.concat_tables([t.slice(0, 1), pa.table(row, schema=t.schema), t.slice(1)]))
    rc = main(["preprocess", "av2", str(log.parent), str(tmp_path / "out"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 1
    failed = [line for line in out.splitlines() if line.startswith("FAILED")]
    assert len(failed) == 1 and "rows 0 and 1 differ in tz_m" in failed[0]
    assert not (tmp_path / "out" / f"{log.name}.h5").exists()


# --- sweep timing -------------------------------------------------------------------------------
def test_two_lidar_files_with_one_timestamp(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    ts = _stamps(log)[2]
    lidar = log / "sensors" / "lidar"
    shutil.copy(lidar / f"{ts}.feather", lidar / f"0{ts}.feather")
    msg = _fail(log, tmp_path)
    assert f"lidar files {log}/sensors/lidar/0{ts}.feather and {ts}.feather have the same timestamp {ts}" in msg


def test_a_sweep_too_close_to_the_previous_one(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    ts = _stamps(log)[2]
    lidar = log / "sensors" / "lidar"
    shutil.copy(lidar / f"{ts}.feather", lidar / f"{ts + 10_000_000}.feather")
    msg = _fail(log, tmp_path)
    assert f"sweeps {ts} and {ts + 10_000_000} are 10.0 ms apart, under half the nominal 100.0 ms" in msg


def _drop_sweep(log: Path, position: int) -> int:
    ts = _stamps(log)[position]
    (log / "sensors" / "lidar" / f"{ts}.feather").unlink()
    return ts


def test_a_dropped_sweep_splits_the_log(sim_raw, sim_out, tmp_path, caplog):
    log = _copy(sim_raw, tmp_path)
    stamps = _stamps(log)
    _drop_sweep(log, 3)                                  # sweeps 0 1 2 | 4 5: a 200 ms gap after 2
    out = tmp_path / "out"
    summary = preprocess_av2(log.parent, out, progress=False)
    assert summary.ok and summary.segments == {log.name: 2}
    assert f"gaps: 1 log(s) split at gaps in their sweeps, into 2 segments ({log.name} 2)" in str(summary)
    gap = f"gap of 200.0 ms between sweeps {stamps[2]} and {stamps[4]} (nominal 100.0 ms: about 1 missing)"
    assert gap in caplog.text
    path = out / f"{log.name}.h5"
    got, want = _frames(path), _frames(sim_out)
    with open_log(path) as r:
        assert list(r.attrs[schema.ATTR_SEGMENT_STARTS]) == [str(stamps[0]), str(stamps[4])]
        assert r.segment_starts == [0, 3]
    # The last sweep before the gap has no pair, like the last sweep of the log: no labels, no ego motion.
    for ts in (stamps[2], stamps[5]):
        assert schema.FLOW not in got[ts] and schema.EGO_MOTION not in got[ts]
        assert got[ts][schema.LIDAR].tobytes() == want[ts][schema.LIDAR].tobytes()
    # Pairs that do not touch the gap keep exactly the labels of the good log.
    for ts in (stamps[0], stamps[1], stamps[4]):
        assert {n: a.tobytes() for n, a in got[ts].items()} == {n: a.tobytes() for n, a in want[ts].items()}
    # No sample pairs across the gap, and history restarts at the segment's first frame.
    ds = SceneFlowDataset(out, num_frames=4)
    assert [[f.timestamp for f in ds[i].frames] for i in range(len(ds))] == [
        [stamps[0]] * 3 + [stamps[1]],
        [stamps[0], stamps[0], stamps[1], stamps[2]],
        [stamps[4]] * 3 + [stamps[5]],
    ]
    assert len(SceneFlowDataset(out, num_frames=2, index="all")) == 3
    index = build_index(out)
    assert index.entries("flow") == [(0, 0), (0, 1), (0, 3)] and index.entries("eval") == [(0, 0)]
    assert len(index.entries("all")) == 5


def test_cli_summary_counts_split_logs(sim_raw, tmp_path, capsys):
    log = _copy(sim_raw, tmp_path)
    shutil.copytree(log, log.parent / "second")
    _drop_sweep(log, 2)
    rc = main(["preprocess", "av2", str(log.parent), str(tmp_path / "out"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "2 written" in out
    assert f"gaps: 1 log(s) split at gaps in their sweeps, into 2 segments ({log.name} 2)" in out
    # Resuming counts the split log from its file.
    assert main(["preprocess", "av2", str(log.parent), str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "2 already complete" in out and f"into 2 segments ({log.name} 2)" in out


def test_good_logs_are_one_segment(sim_out, preprocessed_real):
    from tests.data.conftest import REAL_LOG

    for path in (sim_out, preprocessed_real / f"{REAL_LOG}.h5"):
        with open_log(path) as r:
            assert r.segment_starts == [0]
            assert list(r.attrs[schema.ATTR_SEGMENT_STARTS]) == [str(r.timestamps[0])]
            assert int(r.attrs[schema.ATTR_SCHEMA_VERSION]) == schema.SCHEMA_VERSION == 2


# --- points -------------------------------------------------------------------------------------
def _rewrite_sweep(log: Path, position: int, change) -> int:
    ts = _stamps(log)[position]
    path = log / "sensors" / "lidar" / f"{ts}.feather"
    t = feather.read_table(path)
    cols = {c: t.column(c).to_numpy().copy() for c in t.column_names}
    change(cols)
    feather.write_feather(pa.table({c: pa.array(v, type=t.schema.field(c).type) for c, v in cols.items()}), path)
    return ts


def test_points_beyond_a_few_km_are_an_error(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)

    def far(cols):
        cols["y"][:7] = 40_000.0

    ts = _rewrite_sweep(log, 4, far)
    msg = _fail(log, tmp_path)
    assert f"sweep {ts} (" in msg and f"{ts}.feather): 7 of" in msg and "beyond 5,000 m (column y" in msg


def test_an_all_zero_sweep_is_an_error(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)

    def zero(cols):
        for c in "xyz":
            cols[c][:] = 0

    ts = _rewrite_sweep(log, 1, zero)
    assert f"sweep {ts} " in (msg := _fail(log, tmp_path)) and "every point is (0, 0, 0)" in msg


def test_nan_points_in_a_sweep_are_an_error(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)

    def nan(cols):
        cols["z"][5:8] = np.nan

    ts = _rewrite_sweep(log, 2, nan)
    assert f"sweep {ts} " in (msg := _fail(log, tmp_path)) and "3 points with NaN/Inf in x, y or z" in msg


# --- outputs of failed logs ---------------------------------------------------------------------
def test_a_log_that_fails_now_loses_its_earlier_output(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    out = tmp_path / "out"
    assert preprocess_av2(log.parent, out, progress=False).ok
    _drop_sweep(log, 1)  # the raw log changed (sweep count): the file is redone …
    t = _poses(log)
    _write_poses(log, t.filter(pc.not_equal(t.column("timestamp_ns"), _stamps(log)[2])))  # … and fails
    summary = preprocess_av2(log.parent, out, progress=False)
    msg = summary.logs_failed[log.name]
    assert "has no pose for 1 of 5 sweeps" in msg and "removed its earlier output" in msg
    assert sorted(p.name for p in out.iterdir()) == INDEX_FILES
    assert summary.index_counts == {"all": 0, "flow": 0, "eval": 0}


def test_convert_log_raises_before_writing(sim_raw, tmp_path):
    log = _copy(sim_raw, tmp_path)
    _drop_sweep(log, 0)
    lidar = log / "sensors" / "lidar"
    first = _stamps(log)[0]
    shutil.copy(lidar / f"{first}.feather", lidar / f"{first + 1}.feather")
    with pytest.raises(AV2LogError, match=rf"sweeps {first} and {first + 1} are 0.0 ms apart"):
        convert_log(log, tmp_path / "x.h5")
    assert [p.name for p in tmp_path.iterdir()] == ["raw"]  # not even a temp file
