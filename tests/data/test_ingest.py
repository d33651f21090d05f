"""The one ingest pipeline: the writer's shared steps on a source written here (a new source is one
plan), the ground method each log records, shards, the driver's summary, and what OUT paths mean."""
from __future__ import annotations

import json

import numpy as np
import pytest

from deltaflow.cli.main import main
from deltaflow.cli.preprocess import single_log_out
from deltaflow.data import schema
from deltaflow.data.ground import GroundFit, GroundTally
from deltaflow.data.h5io import open_log
from deltaflow.data.ingest.attrs import FitGroundOptions, LogAttrs
from deltaflow.data.ingest.driver import LogJob, parse_shard, run_logs, take_shard
from deltaflow.data.ingest.frames import Frame, LogPlan
from deltaflow.data.ingest.writer import LogResult, write_log
from deltaflow.geometry import relative_pose, se3_from_rt


class ToyError(ValueError):
    pass


def _cloud(rng, n_ground=20000, height=-1.7):
    """Flat ground around the origin, a wall and a box above it (what linefit and the plane both fit)."""
    r, a = rng.uniform(3, 40, n_ground), rng.uniform(-np.pi, np.pi, n_ground)
    ground = np.c_[r * np.cos(a), r * np.sin(a), height + rng.normal(0, 0.02, n_ground)]
    wall = np.c_[rng.uniform(-20, 20, 5000), np.full(5000, 8.0), height + rng.uniform(0.3, 3, 5000)]
    box = np.c_[rng.uniform(4, 8, 3000), rng.uniform(-3, -1, 3000), height + rng.uniform(0.4, 1.6, 3000)]
    return np.concatenate([ground, wall, box]).astype(np.float32), n_ground


def _plan(points, poses, stamps, labels=None, where="toy log"):
    frames = lambda: (Frame(points[i], poses[i], {"extra_ds": np.full(3, i)}, where=f"{where} frame {i}")  # noqa: E731
                      for i in range(len(stamps)))
    attrs = LogAttrs(source="toy:log", source_num_sweeps=len(stamps), record_interval=True,
                     gt_options=FitGroundOptions(ground="ransac", ground_threshold_m=0.3).model_dump_json())
    return LogPlan(where=where, error=ToyError, stamps=stamps, keys=stamps, names=[f"#{i}" for i in range(len(stamps))],
                   time_unit="ns", attrs=attrs, frames=frames, ground=GroundFit("ransac"), labels=labels)


def test_a_source_is_a_plan_and_its_frames(tmp_path):
    """Ego motion and the source's labels for each pair within a segment, none across the gap; a label
    rule's None drops the pair's datasets; segments, measured rate, poses check and ground recorded."""
    rng = np.random.default_rng(0)
    pts, n_ground = _cloud(rng)
    poses = [se3_from_rt(np.eye(3), [0.0, 0.0, 0.0]) for _ in range(5)]
    stamps = [0, 100_000_000, 200_000_000, 500_000_000, 600_000_000]   # a gap after frame 2
    seen = []

    def labels(cur, nxt, arrays):
        seen.append(int(cur.arrays["extra_ds"][0]))
        if seen[-1] == 1:
            return None
        return {schema.FLOW: np.zeros((len(cur.points), 3), np.float32) + seen[-1]}

    out = tmp_path / "toy.h5"
    r = write_log(_plan([pts] * 5, poses, stamps, labels), out)
    assert seen == [0, 1, 3]                 # frame 2 ends a segment, frame 4 the log
    assert (r.frames, r.segments, r.labelled, r.ground) == (5, 2, 2, "ransac")
    assert r.pose_check.startswith("poses check: ok")
    with open_log(out) as f:
        assert f.segment_starts == [0, 3]
        assert f.attrs[schema.ATTR_GROUND_METHOD] == "ransac" and f.attrs[schema.ATTR_FRAME_RATE] == pytest.approx(10.0)
        assert f.attrs[schema.ATTR_MEASURED_INTERVAL_S] == pytest.approx(0.1)
        assert json.loads(f.attrs[schema.ATTR_GT_OPTIONS]) == {"ground": "ransac", "ground_threshold_m": 0.3}
        has = {t: (f.has(t, schema.EGO_MOTION), f.has(t, schema.FLOW)) for t in f.timestamps}
        assert has == {0: (True, True), 100_000_000: (False, False), 200_000_000: (False, False),
                       500_000_000: (True, True), 600_000_000: (False, False)}
        assert np.array_equal(f.read(0, schema.EGO_MOTION), relative_pose(poses[1], poses[0]))
        assert f.read(500_000_000, schema.FLOW)[0, 0] == 3.0 and list(f.read(600_000_000, "extra_ds")) == [4, 4, 4]
        gm = f.read(0, schema.GROUND_MASK)
        assert gm[:n_ground].mean() > 0.99 and gm[n_ground:].mean() < 0.03


def test_bad_frames_are_one_line_and_leave_no_file(tmp_path):
    rng = np.random.default_rng(1)
    pts, _ = _cloud(rng)
    eye = [np.eye(4)] * 3
    far = pts.copy()
    far[0, 0] = 9000.0
    with pytest.raises(ToyError, match=r"^toy log frame 2: 1 of [\d,]+ points beyond 5,000 m"):
        write_log(_plan([pts, pts, far], eye, [0, 10, 20]), tmp_path / "a.h5")
    with pytest.raises(ToyError, match=r"^toy log: sweeps #0 and #1 have the same time"):
        write_log(_plan([pts] * 3, eye, [0, 0, 20]), tmp_path / "a.h5")
    plan = _plan([pts] * 3, eye, [0, 10, 20])
    plan.frames = lambda: iter([Frame(pts, np.eye(4))] * 2)
    with pytest.raises(ToyError, match=r"^toy log: 3 frames listed, but only 2 read"):
        write_log(plan, tmp_path / "a.h5")
    assert not list(tmp_path.iterdir())


def test_the_ground_method_recorded_is_the_one_used():
    t = GroundTally()
    assert t.describe() == "none"
    for used in ["linefit"] * 3:
        t.add(used)
    assert t.describe() == "linefit"
    t.add("ransac")
    assert t.describe() == "linefit (RANSAC plane on 1 of 4 frames linefit could not fit)"
    only = GroundTally()
    for used in ["ransac", "ransac", "none"]:
        only.add(used)
    assert only.describe() == "ransac (no ground on 1 of 3 frames (under 3 points))"


def test_linefit_fallback_is_recorded_per_log(tmp_path):
    """A sparse frame is the RANSAC plane's: the file says so (gt_options keeps the method asked for)."""
    pytest.importorskip("linefit")
    from deltaflow.data.folder import preprocess_folder

    rng = np.random.default_rng(2)
    dense, _ = _cloud(rng)
    src = tmp_path / "scans"
    src.mkdir()
    np.save(src / "0.npy", dense)
    np.save(src / "1.npy", dense[::40])            # too few points per angular segment for linefit
    (src / "poses.txt").write_text("\n".join(" ".join(map(str, np.eye(4)[:3].ravel())) for _ in range(2)))
    s = preprocess_folder(src, tmp_path / "o.h5", ground="linefit", progress=False, trust_poses=True)
    assert s["ground"] == "linefit (RANSAC plane on 1 of 2 frames linefit could not fit)"
    with open_log(tmp_path / "o.h5") as f:
        assert f.attrs[schema.ATTR_GROUND_METHOD] == s["ground"] and f.gt_options["ground"] == "linefit"


def test_shards_take_log_k_when_k_mod_n_is_i():
    names = [f"log{k}" for k in (3, 0, 5, 1, 4, 2)]
    got = [take_shard(names, (i, 3), name=str) for i in range(3)]
    assert got == [["log0", "log3"], ["log1", "log4"], ["log2", "log5"]]
    assert parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "1", "a/b", "0/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


def _fake_convert(spec, out_path, on_frame):
    """A module-level convert, as workers import it: fails on spec 'bad'."""
    if spec == "bad":
        raise ToyError(f"{out_path}: broken on purpose")
    return LogResult(frames=spec, points=10 * spec, segments=2 if spec == 3 else 1, ground="ransac")


def test_the_driver_runs_the_shard_and_sums_it_up(tmp_path):
    jobs = [LogJob(f"l{k}", tmp_path / f"l{k}.h5", spec, f"log l{k}") for k, spec in enumerate([1, "bad", 3, 4])]
    s = run_logs(_fake_convert, jobs, is_complete=lambda j: False, shard=(0, 2), progress=False)
    assert (s.logs_total, s.logs_written, s.frames, s.points, s.segments) == (2, ["l0", "l2"], 4, 40, {"l2": 2})
    assert s.ok and s.ground == "ransac"
    s = run_logs(_fake_convert, jobs, is_complete=lambda j: False, shard=(1, 2), progress=False)
    assert list(s.logs_failed) == ["l1"] and "broken on purpose" in s.logs_failed["l1"] and not s.ok
    assert "FAILED l1: " in str(s) and "logs: 2 in shard, 1 written, 0 already complete, 1 failed" in str(s)


def test_out_paths_mean_what_they_say(tmp_path):
    (tmp_path / "there").mkdir()
    assert single_log_out(str(tmp_path / "there"), "run") == tmp_path / "there" / "run.h5"
    assert single_log_out(f"{tmp_path / 'new'}/", "run") == tmp_path / "new" / "run.h5"
    assert single_log_out(str(tmp_path / "run.h5"), "x") == tmp_path / "run.h5"
    with pytest.raises(ValueError, match=r"no such folder, and no file suffix: give .*run\.h5 for the file or .*run/"):
        single_log_out(str(tmp_path / "run"), "x")


def test_one_log_sources_take_a_shard(tmp_path, capsys):
    rng = np.random.default_rng(3)
    pts, _ = _cloud(rng, n_ground=3000)
    src = tmp_path / "scans"
    src.mkdir()
    for k in range(2):
        np.save(src / f"{k}.npy", pts)
    (src / "poses.txt").write_text("\n".join(" ".join(map(str, np.eye(4)[:3].ravel())) for _ in range(2)))
    args = ["preprocess", "folder", str(src), f"{tmp_path / 'out'}/", "--ground", "none", "--no-progress"]
    assert main(args + ["--shard", "1/2"]) == 0
    assert "shard 1/2: nothing to do" in capsys.readouterr().out and not (tmp_path / "out").exists()
    assert main(args + ["--shard", "0/2"]) == 0 and (tmp_path / "out" / "scans.h5").is_file()
    assert main(["preprocess", "folder", str(src), str(tmp_path / "noext"), "--no-progress"]) == 1
    assert "no such folder, and no file suffix" in capsys.readouterr().err and not (tmp_path / "noext").exists()
