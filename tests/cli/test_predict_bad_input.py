"""``deltaflow predict`` and ``deltaflow info``: every slip is one line on stderr naming the file or option
and the fix, exit status 1 (2 for argparse usage errors), and no output file that looks complete."""
import numpy as np
import pytest
import torch

from deltaflow.cli.main import main


def sample(tmp_path, n=3, points=200, **edit):
    rng = np.random.default_rng(0)
    arrays = {}
    for i in range(n):
        arrays[f"frame{i}"] = rng.uniform(-10, 10, (points, 3)).astype(np.float32)
        pose = np.eye(4)
        pose[0, 3] = 0.5 * i
        arrays[f"pose{i}"] = pose
    arrays.update(edit)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = tmp_path / "sample.npz"
    np.savez(path, **arrays)
    return path


def run(capsys, *argv):
    rc = main(list(argv))
    err = capsys.readouterr().err.strip()
    return rc, err


def assert_one_line(err, *words):
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, f"{w!r} not in {err!r}"


@pytest.fixture
def out(tmp_path):
    return tmp_path / "flow.npy"


def test_good_sample_writes_flow(tmp_path, capsys, out):
    rc = main(["predict", "ego-motion", str(sample(tmp_path)), "-o", str(out), "--num-frames", "3"])
    assert rc == 0 and np.load(out).shape == (200, 3)
    assert "weights: none" in capsys.readouterr().out
    assert not list(tmp_path.glob(".*tmp-*"))


@pytest.mark.parametrize("case, argv_edit, words", [
    ("missing input", {"input": "nope.npz"}, ["nope.npz", "no such file"]),
    ("unknown model", {"model": "deltaflow-lcoal"}, ["'deltaflow-lcoal'", "is neither bundled weights, a weights or checkpoint file nor a preset"]),
    ("missing checkpoint", {"model": "missing.ckpt"}, ["missing.ckpt", "does not exist"]),
    ("cuda without CUDA", {"extra": ["--device", "cuda"]}, ["device 'cuda'", "devices here: cpu"]),
    ("bad device name", {"extra": ["--device", "gpu0"]}, ["'gpu0'", "devices here"]),
    ("num-frames 1", {"extra": ["--num-frames", "1"]}, ["num_frames must be ≥ 2"]),
    ("frames mismatch", {"extra": ["--num-frames", "5"]}, ["num_frames=5", "got 3", "duplicate the oldest"]),
])
def test_command_line_slips(tmp_path, capsys, out, case, argv_edit, words):
    if case == "cuda without CUDA" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    model = argv_edit.get("model", "ego-motion")
    if model == "missing.ckpt":
        model = str(tmp_path / "missing.ckpt")
    inp = str(tmp_path / argv_edit["input"]) if "input" in argv_edit else str(sample(tmp_path))
    extra = argv_edit.get("extra", ["--num-frames", "3"])
    rc, err = run(capsys, "predict", model, inp, "-o", str(out), *extra)
    assert rc == 1
    assert_one_line(err, "deltaflow predict: error:", *words)
    assert not out.exists()


@pytest.mark.parametrize("case, edit, words", [
    ("no frames", {"frame0": None, "frame1": None, "frame2": None}, ["no frame0, frame1"]),
    ("gap in numbering", {"frame1": None, "pose1": None}, ["numbered 0..1 without gaps", "[0, 2]"]),
    ("missing pose", {"pose2": None}, ["missing pose2"]),
    ("non-rigid pose", {"pose0": np.diag([2.0, 1.0, 1.0, 1.0])}, ["pose of frame 0 of 3", "not a rigid transform"]),
    ("pose with NaN", {"pose1": np.full((4, 4), np.nan)}, ["pose of frame 1 of 3", "NaN"]),
    ("pose not 4x4", {"pose1": np.eye(3)}, ["pose of frame 1 of 3", "4x4"]),
    ("points not (N, 3)", {"frame2": np.zeros((10, 2), np.float32)}, ["frame 2 of 3", "shape (N, 3)"]),
    ("ground mask of wrong length", {"ground0": np.zeros(5, bool), "ground1": np.zeros(200, bool),
                                     "ground2": np.zeros(200, bool)}, ["frame 0 of 3", "ground mask has shape (5,)"]),
])
def test_bad_sample_files(tmp_path, capsys, out, case, edit, words):
    path = sample(tmp_path, **edit)
    rc, err = run(capsys, "predict", "ego-motion", str(path), "-o", str(out), "--num-frames", "3")
    assert rc == 1
    assert_one_line(err, "deltaflow predict: error:", str(path), *words)
    assert not out.exists()


def test_not_an_npz(tmp_path, capsys, out):
    bad = tmp_path / "sample.npz"
    bad.write_bytes(b"not a zip")
    rc, err = run(capsys, "predict", "ego-motion", str(bad), "-o", str(out), "--num-frames", "3")
    assert rc == 1
    assert_one_line(err, str(bad))
    assert not out.exists()


def test_output_is_a_folder_or_under_a_file(tmp_path, capsys):
    inp = str(sample(tmp_path))
    folder = tmp_path / "flow.npy"
    folder.mkdir()
    rc, err = run(capsys, "predict", "ego-motion", inp, "-o", str(folder), "--num-frames", "3")
    assert rc == 1
    assert_one_line(err, str(folder), "exists as a folder")
    blocker = tmp_path / "results"
    blocker.write_text("a file")
    rc, err = run(capsys, "predict", "ego-motion", inp, "-o", str(blocker / "flow.npy"), "--num-frames", "3")
    assert rc == 1
    assert_one_line(err, str(blocker), "exists as a file")
    assert blocker.read_text() == "a file" and not list(tmp_path.glob(".*tmp-*"))


def test_corrupt_checkpoint(tmp_path, capsys, out):
    bad = tmp_path / "model.ckpt"
    bad.write_bytes(b"\x00" * 64)
    rc, err = run(capsys, "predict", str(bad), str(sample(tmp_path)), "-o", str(out))
    assert rc == 1
    assert_one_line(err, str(bad), "not a readable PyTorch checkpoint")
    rc, err = run(capsys, "info", "--model", str(bad))
    assert rc == 1
    assert_one_line(err, "deltaflow info: error:", str(bad))
    assert not out.exists()


def test_checkpoint_of_unknown_layout(tmp_path, capsys, out):
    path = tmp_path / "other.ckpt"
    torch.save({"weights": {}}, path)
    rc, err = run(capsys, "predict", str(path), str(sample(tmp_path)), "-o", str(out))
    assert rc == 1
    assert_one_line(err, str(path), "no 'state_dict' entry")


def test_strict_load_errors_stay_one_line(tmp_path, capsys, out, fixtures_dir):
    raw = torch.load(fixtures_dir / "deltaflow_small_5f" / "reference.ckpt", weights_only=False)
    del raw["state_dict"]["model.flowdecoder.PPmodel_flow.3.bias"]
    path = tmp_path / "bad.ckpt"
    torch.save(raw, path)
    rc, err = run(capsys, "predict", str(path), str(sample(tmp_path, n=5)), "-o", str(out))
    assert rc == 1
    assert_one_line(err, "does not match the model", "missing (1): flowdecoder.PPmodel_flow.3.bias")


def test_unexpected_bug_is_one_line_without_traceback(capsys, monkeypatch):
    import deltaflow.cli.info as info

    monkeypatch.setattr(info, "run", lambda args: {}["boom"])   # the parser reads info.run when main builds it
    rc, err = run(capsys, "info")
    assert rc == 3
    assert_one_line(err, "internal error: KeyError", "--debug")


def test_an_output_that_is_not_npy_is_refused_not_renamed(tmp_path, capsys):
    rc, err = run(capsys, "predict", "ego-motion", str(sample(tmp_path)), "-o", str(tmp_path / "flow.txt"),
                  "--num-frames", "3")
    assert rc == 1
    assert_one_line(err, "flow.txt: one sample's flow is written as an .npy array", "ending in .npy")
    assert not (tmp_path / "flow.npy").exists() and not (tmp_path / "flow.txt").exists()
