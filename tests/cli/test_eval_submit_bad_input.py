"""``deltaflow eval``, ``submit`` and ``validate-submission`` on messy data and everyday slips: each is
one line on stderr naming the path or option and the fix, exit status 1 (2 for argparse usage
errors), no traceback, and no output that looks complete (no JSON, no archive, no temporary)."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

import deltaflow
from deltaflow.cli.main import main
from tests.metrics.logs import LOG_ID, NUM_SWEEPS, write_log


@pytest.fixture
def data(tmp_path):
    """One labelled log (eval masks at positions 0 and 5, stored predictions ``pred``)."""
    d = tmp_path / "data"
    d.mkdir()
    write_log(d / f"{LOG_ID}.h5", np.random.default_rng(0))
    return d


@pytest.fixture
def test_split(tmp_path):
    """Two unlabelled logs (no flow, no eval masks), as a test split: predictions only."""
    d = tmp_path / "test"
    d.mkdir()
    for k in range(2):
        write_log(d / f"log-t{k}.h5", np.random.default_rng(10 + k), labels=False, eval_positions=())
    return d


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err.strip()


def assert_one_line(err, command, *words):
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"deltaflow {command}: error: "), err
    for w in words:
        assert w in err, f"{w!r} not in {err!r}"


def usage_error(capsys, *argv):
    """An argparse error: exit status 2 and its last line."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "Traceback" not in err, err
    return err.splitlines()[-1]


def no_archive_left(path):
    assert not path.exists(), path
    assert not list(path.parent.glob(f".{path.name}.tmp-*")), "temporary left behind"


# ----------------------------------------------------------------------------- eval

@pytest.mark.parametrize("value, words", [
    ("-1", ["argument --limit: must be ≥ 1", "got -1", "leave it out"]),
    ("0", ["argument --limit: must be ≥ 1", "got 0"]),
    ("five", ["argument --limit: expected a whole number ≥ 1, got 'five'"]),
])
def test_limit_below_one_is_a_usage_error(data, tmp_path, capsys, value, words):
    # Before: --limit -1 scored 5 of 6 frames without a word; --limit 0 said "no frames in the index".
    last = usage_error(capsys, "eval", data, "--predictions", "pred", "--index", "flow", "--limit", value,
                       "--out", tmp_path / "out")
    assert last.startswith("deltaflow eval: error: ")
    for w in words:
        assert w in last
    assert not (tmp_path / "out").exists()


def test_limit_one_scores_exactly_one_frame(data, tmp_path, capsys):
    rc, out, _ = run(capsys, "eval", data, "--predictions", "pred", "--index", "flow", "--limit", "1",
                     "--out", tmp_path / "out")
    assert rc == 0 and "1 frames, protocol official" in out
    assert json.loads((tmp_path / "out" / "eval.json").read_text())["num_frames"] == 1


@pytest.mark.parametrize("index", ["eval", "flow"])
def test_eval_on_unlabelled_logs_says_they_have_no_labels(test_split, tmp_path, capsys, index):
    # Before: "no frames in the 'eval' index", not saying why.
    rc, _, err = run(capsys, "eval", test_split, "--predictions", "pred", "--index", index, "--out", tmp_path / "out")
    assert rc == 1
    assert_one_line(err, "eval", str(test_split), "none of its 2 logs has ground-truth flow", "unlabelled logs",
                    "eval needs labelled logs", "deltaflow submit", "deltaflow predict")
    assert not (tmp_path / "out").exists()


def test_unlabelled_logs_beside_labelled_ones_are_named_and_not_scored(data, tmp_path, capsys):
    write_log(data / "log-t.h5", np.random.default_rng(5), labels=False, eval_positions=())
    rc, _, err = run(capsys, "eval", data, "--predictions", "pred", "--index", "flow", "--out", tmp_path / "out")
    assert rc == 0
    assert "note: 1 of 2 logs have no ground-truth flow and are not scored: log-t" in err
    assert json.loads((tmp_path / "out" / "eval.json").read_text())["num_frames"] == NUM_SWEEPS - 1


def test_out_is_a_file(data, tmp_path, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("notes")
    # Before: "[Errno 17] File exists: '…/results'".
    rc, _, err = run(capsys, "eval", data, "--predictions", "pred", "--out", blocker)
    assert rc == 1
    assert_one_line(err, "eval", f"cannot use {blocker} as the output folder: it exists as a file",
                    "remove it or choose another")
    assert blocker.read_text() == "notes"
    # …and a folder below a file (before: "[Errno 20] Not a directory").
    rc, _, err = run(capsys, "eval", data, "--predictions", "pred", "--out", blocker / "sub")
    assert rc == 1
    assert_one_line(err, "eval", f"{blocker} exists as a file, not a folder")


@pytest.mark.parametrize("command", ["eval", "submit", "validate-submission"])
@pytest.mark.parametrize("case", ["missing", "empty", "data root", "not hdf5"])
def test_data_folder_that_holds_no_logs(data, tmp_path, capsys, command, case):
    if case == "missing":
        where, words = tmp_path / "nope", ["no such folder", "preprocessed .h5 logs"]
    elif case == "empty":
        where, words = tmp_path / "empty", ["no .h5 logs in this folder", "`deltaflow preprocess`"]
        where.mkdir()
    elif case == "data root":   # the root of the splits instead of a split
        where, words = tmp_path, ["no .h5 logs in this folder", "its subfolders data", "give one of them"]
    else:
        where, words = tmp_path / "notes.h5", ["notes.h5", "not a readable HDF5 file"]
        where.write_text("not hdf5")
    archive = tmp_path / "sub.zip"
    if command == "eval":
        argv = ["eval", where, "--predictions", "pred", "--out", tmp_path / "out"]
    elif command == "submit":
        argv = ["submit", where, "--predictions", "pred", "-o", archive, "--supervised"]
    else:
        assert main(["submit", str(data), "--predictions", "pred", "-o", str(archive), "--supervised"]) == 0
        capsys.readouterr()
        argv = ["validate-submission", archive, where]
    rc, _, err = run(capsys, *argv)
    assert rc == 1
    assert_one_line(err, command, *words)
    assert not (tmp_path / "out").exists()
    if command == "submit":
        no_archive_left(archive)


def test_corrupt_resume_state_names_the_file_and_restart(data, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "eval.state.pkl").write_bytes(b"\x80\x04 truncated")
    rc, _, err = run(capsys, "eval", data, "--predictions", "pred", "--out", out)
    assert rc == 1
    assert_one_line(err, "eval", "eval.state.pkl: unreadable evaluation state", "delete it or pass --restart")
    assert not (out / "eval.json").exists()
    rc, _, _ = run(capsys, "eval", data, "--predictions", "pred", "--out", out, "--restart")
    assert rc == 0 and (out / "eval.json").is_file()


def test_eval_mask_asked_for_on_frames_without_one(data, capsys):
    rc, _, err = run(capsys, "eval", data, "--predictions", "pred", "--index", "flow", "--mask", "eval_mask")
    assert rc == 1
    assert_one_line(err, "eval", "--mask eval_mask, but 4 of 6 frames have no eval_mask",
                    f"first {LOG_ID}/1100", "use --mask auto, non_ground or all")


def test_output_name_with_a_folder(data, tmp_path, capsys):
    rc, _, err = run(capsys, "eval", data, "--predictions", "pred", "--out", tmp_path / "out", "--name", "a/b")
    assert rc == 1
    assert_one_line(err, "eval", "name 'a/b' must be a plain file name")
    assert not (tmp_path / "out").exists()


def test_old_submission_options_of_eval_point_to_the_new_commands(data, tmp_path, capsys):
    last = usage_error(capsys, "eval", data, "--predictions", "pred", "--write-submission", "v2")
    assert "--write-submission is now its own command: deltaflow submit DATA" in last
    last = usage_error(capsys, "eval", "--validate-submission", tmp_path / "x.zip")
    assert "--validate-submission is now its own command: deltaflow validate-submission ZIP" in last


def test_eval_needs_a_prediction_source(data, capsys):
    last = usage_error(capsys, "eval", data)
    assert "one of the arguments --predictions --model is required" in last


# ----------------------------------------------------------------------------- submit

def test_v2_without_supervised_flag(data, tmp_path, capsys):
    archive = tmp_path / "sub.zip"
    rc, _, err = run(capsys, "submit", data, "--predictions", "pred", "--format", "v2", "-o", archive)
    assert rc == 1
    assert_one_line(err, "submit", "records whether the method is supervised", "pass --supervised or --unsupervised")
    no_archive_left(archive)


def test_output_path_is_an_existing_folder(data, tmp_path, capsys):
    folder = tmp_path / "sub.zip"
    (folder / "keep").mkdir(parents=True)
    rc, _, err = run(capsys, "submit", data, "--predictions", "pred", "-o", folder, "--supervised")
    assert rc == 1
    assert_one_line(err, "submit", f"cannot write {folder}: it exists as a folder", "submission.zip")
    assert sorted(p.name for p in folder.iterdir()) == ["keep"]


@pytest.mark.parametrize("case", ["no .zip suffix", "below a file"])
def test_output_path_slips(data, tmp_path, capsys, case):
    if case == "no .zip suffix":
        archive, words = tmp_path / "submission", ["a leaderboard archive is a .zip file", "ending in .zip"]
    else:
        (tmp_path / "runs").write_text("a file")
        archive, words = tmp_path / "runs" / "sub.zip", [f"{tmp_path / 'runs'} exists as a file, not a folder"]
    rc, _, err = run(capsys, "submit", data, "--predictions", "pred", "-o", archive, "--unsupervised")
    assert rc == 1
    assert_one_line(err, "submit", *words)
    assert not archive.exists()


@pytest.mark.parametrize("fmt", ["v1", "v2"])
def test_prediction_dataset_not_in_the_logs(data, tmp_path, capsys, fmt):
    archive = tmp_path / "sub.zip"
    rc, _, err = run(capsys, "submit", data, "--predictions", "prediction", "--format", fmt, "-o", archive,
                     "--supervised")
    assert rc == 1
    assert_one_line(err, "submit", f"{LOG_ID}.h5 frame 1000: no prediction dataset 'prediction'", "pred")
    no_archive_left(archive)


def test_bad_frame_mid_run_leaves_no_archive_and_keeps_the_previous_one(data, tmp_path, capsys):
    from deltaflow.data.h5io import add_datasets, open_log

    archive = tmp_path / "sub.zip"
    assert main(["submit", str(data), "--predictions", "pred", "-o", str(archive), "--supervised"]) == 0
    before = archive.read_bytes()
    with open_log(data / f"{LOG_ID}.h5") as r:
        broken = r.read(1500, "pred").copy()
    broken[3] = np.inf
    add_datasets(data / f"{LOG_ID}.h5", {1500: {"pred": broken}}, overwrite=True)
    capsys.readouterr()
    rc, _, err = run(capsys, "submit", data, "--predictions", "pred", "-o", archive, "--unsupervised")
    assert rc == 1 and "Traceback" not in err
    assert err.splitlines()[-1] == f"deltaflow submit: error: {LOG_ID}/1500: prediction has NaN/Inf values"
    assert archive.read_bytes() == before   # the earlier, complete archive is untouched
    assert not list(tmp_path.glob(".sub.zip.tmp-*"))


def test_missing_checkpoint(data, tmp_path, capsys):
    archive = tmp_path / "sub.zip"
    rc, _, err = run(capsys, "submit", data, "--model", tmp_path / "missing.ckpt", "-o", archive, "--supervised")
    assert rc == 1
    assert_one_line(err, "submit", "missing.ckpt")
    no_archive_left(archive)


def test_v1_needs_eval_masks(test_split, tmp_path, capsys):
    archive = tmp_path / "sub.zip"
    rc, _, err = run(capsys, "submit", test_split, "--predictions", "pred", "--format", "v1", "-o", archive)
    assert rc == 1
    assert_one_line(err, "submit", "no frame has an 'eval_mask'", "--format v2")
    no_archive_left(archive)


def test_submit_usage_errors(data, tmp_path, capsys):
    assert "the following arguments are required: -o/--out" in usage_error(
        capsys, "submit", data, "--predictions", "pred", "--supervised")
    assert "not allowed with argument --supervised" in usage_error(
        capsys, "submit", data, "--predictions", "pred", "-o", tmp_path / "s.zip", "--supervised", "--unsupervised")
    no_archive_left(tmp_path / "s.zip")


def test_unlabelled_test_split_submits_and_validates(test_split, tmp_path, capsys):
    archive = tmp_path / "sub.zip"
    rc, out, _ = run(capsys, "submit", test_split, "--predictions", "pred", "-o", archive, "--unsupervised")
    assert rc == 0 and "4 files of 2 logs" in out and "validated (v2)" in out
    # Options between the positionals, as in `validate-submission ZIP --format v2 DATA`.
    rc, out, err = run(capsys, "validate-submission", archive, "--format", "v2", test_split)
    assert rc == 0 and f"{archive}: valid v2 submission: 4 files of 2 logs" in out and not err


# ----------------------------------------------------------------------------- validate-submission

def _archive(data, tmp_path):
    archive = tmp_path / "sub.zip"
    assert main(["submit", str(data), "--predictions", "pred", "-o", str(archive), "--supervised"]) == 0
    return archive


@pytest.mark.parametrize("case, words", [
    ("zero bytes", ["empty file (0 bytes), not a zip archive", "write it again with `deltaflow submit`"]),
    ("truncated", ["not a zip archive (", "truncated or another kind of file"]),
    ("missing", ["no such file", "`deltaflow submit`"]),
    ("a folder", ["a folder, not a .zip archive", "give the archive first, then DATA"]),
])
def test_unreadable_archive(data, tmp_path, capsys, case, words):
    path = tmp_path / "bad.zip"
    if case == "zero bytes":
        path.write_bytes(b"")
    elif case == "truncated":   # a copy cut short: the zip's directory at its end is missing
        path.write_bytes(_archive(data, tmp_path).read_bytes()[:300])
    elif case == "a folder":
        path = data
    capsys.readouterr()
    rc, out, err = run(capsys, "validate-submission", path, "--format", "v2")
    assert rc == 1 and "valid" not in out
    assert_one_line(err, "validate-submission", str(path), *words)


def test_corrupt_member_is_listed_as_a_problem(data, tmp_path, capsys):
    archive = _archive(data, tmp_path)
    raw = bytearray(archive.read_bytes())
    with zipfile.ZipFile(archive) as zf:
        info = zf.getinfo("metadata.json")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[start:start + 4] = b"\xff\xff\xff\xff"   # the compressed bytes of metadata.json
    archive.write_bytes(bytes(raw))
    capsys.readouterr()
    rc, _, err = run(capsys, "validate-submission", archive)
    assert rc == 1 and "Traceback" not in err
    assert f"{archive}: metadata.json: unreadable" in err
    assert err.splitlines()[-1] == f"{archive}: INVALID v2 submission (1 problems)"


def test_wrong_format_is_named(data, tmp_path, capsys):
    archive = _archive(data, tmp_path)
    capsys.readouterr()
    rc, _, err = run(capsys, "validate-submission", archive, data, "--format", "v1")
    assert rc == 1
    assert f"{archive}: this looks like a v2 archive: check it with --format v2" in err
    assert "INVALID v1 submission" in err.splitlines()[-1]


def test_archive_of_other_logs(data, test_split, tmp_path, capsys):
    archive = _archive(data, tmp_path)
    capsys.readouterr()
    rc, _, err = run(capsys, "validate-submission", archive, test_split)
    assert rc == 1
    assert f"{archive}: {LOG_ID}: log not expected in this split" in err
    assert f"{archive}: log-t0: log missing from the archive" in err


# ----------------------------------------------------------------------------- Python API

def test_python_api_runs_the_same_evaluation(data, tmp_path, capsys):
    assert main(["eval", str(data), "--predictions", "pred", "--out", str(tmp_path / "cli")]) == 0
    cli = json.loads((tmp_path / "cli" / "eval.json").read_text())
    res = deltaflow.metrics.evaluate_logs(data, predictions="pred")
    assert res["num_frames"] == cli["num_frames"] == 2 and res["mask_kinds"] == cli["mask_kinds"] == ["eval_mask"]
    assert res["threeway"]["mean"] == pytest.approx(cli["threeway"]["mean"], abs=0)
    assert res["frame_rate_hz"] == pytest.approx(10.0) and res["files"] == []
    with pytest.raises(ValueError, match=r"limit must be a whole number ≥ 1 .*got 0"):
        deltaflow.metrics.evaluate_logs(data, predictions="pred", limit=0)
    with pytest.raises(ValueError, match="give exactly one prediction source"):
        deltaflow.metrics.evaluate_logs(data)
    with pytest.raises(ValueError, match=r"supervised=True/False"):
        deltaflow.metrics.write_submission(data, tmp_path / "s.zip", "v2", predictions="pred")
    report = deltaflow.metrics.write_submission(data, tmp_path / "s.zip", "v2", predictions="pred", supervised=False)
    assert report.ok and deltaflow.metrics.check_submission(tmp_path / "s.zip", "v2", data).ok


def test_a_missing_predictions_file_is_not_read_as_a_dataset_name(data, tmp_path, capsys):
    rc, _, err = run(capsys, "eval", data, "--predictions", str(tmp_path / "nope" / "flows.h5"))
    assert rc == 1
    assert_one_line(err, "eval", f"{tmp_path / 'nope' / 'flows.h5'}: no such predictions file", "deltaflow predict DATA")


def test_python_api_takes_a_loaded_model_or_a_spec_loaded_when_needed(data, tmp_path):
    """One route for a model: a loaded one, or a ModelSpec that is loaded after the checks and only if a
    frame is left to score (its ego_precision override is part of the resume settings)."""
    loads = []
    spec = deltaflow.ModelSpec("ego-motion", device="cpu", overrides={"ego_precision": "reference"},
                               on_load=loads.append)
    with pytest.raises(ValueError, match="limit must be a whole number"):
        deltaflow.metrics.evaluate_logs(data, model=spec, limit=0)
    assert loads == []                                   # a slip fails before any model is loaded
    first = deltaflow.metrics.evaluate_logs(data, model=spec, index="flow", out=tmp_path / "out")
    assert len(loads) == 1 and loads[0].config.ego_precision == "reference"
    assert first["settings"]["model"] == "ego-motion" and first["settings"]["ego_precision"] == "reference"
    again = deltaflow.metrics.evaluate_logs(data, model=spec, index="flow", out=tmp_path / "out")
    assert len(loads) == 1 and again["threeway"]["mean"] == first["threeway"]["mean"]   # resumed: no load
    loaded = deltaflow.metrics.evaluate_logs(data, model=loads[0], index="flow")
    assert loaded["threeway"]["mean"] == first["threeway"]["mean"] and "ego_precision" not in loaded["settings"]
    with pytest.raises(TypeError, match="a loaded model .* or a model spec"):
        deltaflow.metrics.evaluate_logs(data, model="ego-motion")
