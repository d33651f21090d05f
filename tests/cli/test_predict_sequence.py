"""``deltaflow predict DATA --model M -o flows.h5``: every sweep of every log, read back by eval."""
import json

import h5py
import numpy as np
import pytest

from deltaflow.cli.main import main
from deltaflow.data.index import build_index
from deltaflow.inference.sequence import prediction_positions


@pytest.fixture
def data(simulated_training_data):
    return simulated_training_data / "train"


def test_flows_file_holds_every_sweep_with_a_successor_and_eval_reads_it(data, tmp_path, capsys):
    out = tmp_path / "pred" / "flows.h5"
    rc = main(["predict", str(data), "--model", "ego-motion", "-o", str(out), "--no-progress"])
    assert rc == 0 and "next: deltaflow eval" in capsys.readouterr().out
    index = build_index(data)
    with h5py.File(out, "r") as h5:
        assert h5.attrs["deltaflow_file"] == "predictions"
        for lf in index.logs:
            expected = [str(lf.timestamps[p]) for p in prediction_positions(lf)]
            assert sorted(h5[lf.log_id]) == sorted(expected) and len(expected) == len(lf.timestamps) - 1
    assert not list(out.parent.glob(".*"))                      # parts removed, no temporaries
    # Scored from the file = scored from the model directly (ego-motion flow: Mean Dynamic exactly 1).
    runs = {}
    for name, source in (("file", ["--predictions", str(out)]), ("model", ["--model", "ego-motion"])):
        rc = main(["eval", str(data), *source, "--index", "flow", "--out", str(tmp_path / name),
                   "--no-bucket-table"])
        assert rc == 0
        runs[name] = json.loads((tmp_path / name / "eval.json").read_text())
    assert runs["file"]["threeway"] == runs["model"]["threeway"]
    assert runs["file"]["num_frames"] == runs["model"]["num_frames"] >= 3


def test_a_deltaflow_model_batched_equals_one_by_one(data, tmp_path):
    import torch

    import deltaflow
    from deltaflow.inference.sequence import predict_logs

    torch.manual_seed(0)
    model = deltaflow.load("deltaflow-cpu-small", device="cpu", num_frames=3)
    one, two = tmp_path / "a.h5", tmp_path / "b.h5"
    predict_logs(model, data, one, batch_size=1, progress=False)
    predict_logs(model, data, two, batch_size=3, progress=False)
    with h5py.File(one, "r") as a, h5py.File(two, "r") as b:
        for log in a:
            for ts in a[log]:
                assert np.allclose(a[log][ts]["flow"][()], b[log][ts]["flow"][()], atol=1e-5)
    # And each equals model.predict on the same window (history padded inside the log).
    lf = build_index(data).logs[0]
    from deltaflow.data.h5io import open_log

    with open_log(lf.path) as r, h5py.File(one, "r") as a:
        pos = 1
        stamps = [lf.timestamps[p] for p in lf.history_positions(pos, 3)]
        flow = model.predict([r.read(t, "lidar") for t in stamps], [r.read(t, "pose") for t in stamps],
                             [r.read(t, "ground_mask") for t in stamps])
        assert np.array_equal(a[lf.log_id][str(lf.timestamps[pos])]["flow"][()], flow)


def test_resume_keeps_finished_logs(data, tmp_path, capsys):
    out = tmp_path / "flows.h5"
    assert main(["predict", str(data), "--model", "ego-motion", "-o", str(out), "--no-progress"]) == 0
    first = out.read_bytes()
    # A run killed after its first log leaves that log's part: a rerun reuses it.
    from deltaflow.inference import sequence

    parts = sequence._parts_dir(out)
    parts.mkdir()
    model = __import__("deltaflow").load("ego-motion", device="cpu")
    lf = build_index(data).logs[0]
    from deltaflow.data.h5io import LogWriter

    with LogWriter(parts / f"{lf.log_id}.h5", {sequence.ATTR_SETTINGS: sequence._settings(model, 1)}) as w:
        for ts, flow in sequence.predict_log(model, lf).items():
            w.add_frame(ts, {sequence.FLOW: flow})
    out.unlink()
    capsys.readouterr()
    assert main(["predict", str(data), "--model", "ego-motion", "-o", str(out), "--no-progress"]) == 0
    assert "1 log(s) from an earlier run" in capsys.readouterr().out
    with h5py.File(out, "r") as h5:
        assert len(h5) == 1
    assert len(first) > 0 and not parts.exists()


@pytest.mark.parametrize("argv_tail, words", [
    (["--model", "ego-motion", "-o", "{data}/flows.h5"], ["inside the data folder"]),
    (["--model", "ego-motion", "-o", "{tmp}/flows.npy"], ["must end in .h5"]),
    (["--model", "ego-motion", "-o", "{tmp}/x.h5", "--batch-size", "0"], ["--batch-size must be ≥ 1"]),
    (["--model", "deltaflow-lcoal", "-o", "{tmp}/x.h5"], ["is neither bundled weights, a weights or checkpoint file nor a preset"]),
])
def test_folder_slips(data, tmp_path, capsys, argv_tail, words):
    argv = ["predict", str(data)] + [a.format(data=data, tmp=tmp_path) for a in argv_tail] + ["--no-progress"]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert all(w in err for w in words), err
    assert not (data / "flows.h5").exists() and not list(tmp_path.glob("*.h5"))


def test_missing_folder_and_wrong_forms(tmp_path, capsys):
    rc = main(["predict", str(tmp_path / "nope"), "--model", "ego-motion", "-o", str(tmp_path / "f.h5")])
    assert rc == 1 and "no such folder of preprocessed logs" in capsys.readouterr().err
    rc = main(["predict", "ego-motion", "-o", str(tmp_path / "f.npy")])
    assert rc == 1 and "give MODEL sample.npz" in capsys.readouterr().err


def test_eval_of_a_flows_file_of_other_logs_names_the_log(data, tmp_path, capsys):
    out = tmp_path / "flows.h5"
    assert main(["predict", str(data), "--model", "ego-motion", "-o", str(out), "--no-progress"]) == 0
    with h5py.File(out, "r+") as h5:
        for log in list(h5):
            h5.move(log, "other-log")
    capsys.readouterr()
    rc = main(["eval", str(data), "--predictions", str(out), "--index", "flow"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "no log" in err and "other-log" in err and len(err.splitlines()) == 1


def test_unlabelled_logs_suggest_view_not_eval(tmp_path, capsys):
    from deltaflow.data.folder import preprocess_folder
    from tests.data.test_bad_folder_logs import EYE, scan

    src = tmp_path / "scans"
    src.mkdir()
    for i in range(3):
        np.save(src / f"{i}.npy", scan(n_rings=4)[:, :3])
    (src / "poses.txt").write_text("\n".join([EYE] * 3) + "\n")
    preprocess_folder(src, tmp_path / "logs" / "own.h5", ground="none", progress=False)
    rc = main(["predict", str(tmp_path / "logs"), "--model", "ego-motion", "-o", str(tmp_path / "f.h5"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "next: deltaflow view" in out and "no ground truth" in out and "deltaflow eval" not in out
