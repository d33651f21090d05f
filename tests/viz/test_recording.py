"""``deltaflow view``: the Rerun recording read back with Rerun's own reader, and the animation."""
import pytest

from deltaflow.cli.main import main
from deltaflow.data.index import build_index


@pytest.fixture
def flows(simulated_training_data, tmp_path):
    data = simulated_training_data / "train"
    out = tmp_path / "flows.h5"
    assert main(["predict", str(data), "--model", "ego-motion", "-o", str(out), "--no-progress"]) == 0
    return data, out


def test_recording_has_every_sweep_and_entity(flows, tmp_path, capsys):
    pytest.importorskip("rerun", reason="rerun-sdk not installed (viewer extra)")
    from rerun.chunk import RrdReader

    data, path = flows
    rrd = tmp_path / "scene.rrd"
    assert main(["view", str(path), "-o", str(rrd)]) == 0                      # data found from the file
    assert "sweeps of 1 log(s)" in capsys.readouterr().out
    lf = build_index(data).logs[0]
    store = RrdReader(rrd).store()
    schema = store.schema()
    paths = set(schema.entity_paths())
    for name in ("points", "flow", "ego", "ego/now", "error", "dynamic", "static"):   # the log has labels
        assert f"/{lf.log_id}/{name}" in paths, name
    sweeps = set()
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == f"/{lf.log_id}/points":
            sweeps.update(chunk.to_record_batch().column("sweep").to_pylist())
    assert sorted(sweeps) == list(range(len(lf.timestamps) - 1))               # one frame per predicted sweep
    assert not list(tmp_path.glob(".*"))


def test_animation_gif(flows, tmp_path, capsys):
    from PIL import Image

    data, path = flows
    gif = tmp_path / "bev.gif"
    assert main(["view", str(path), "--data", str(data), "--video", str(gif)]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == len(build_index(data).logs[0].timestamps) - 1
    assert not list(tmp_path.glob(".*"))


@pytest.mark.parametrize("argv, words", [
    (["view", "{flows}"], ["give -o scene.rrd"]),
    (["view", "{tmp}/nope.h5", "-o", "{tmp}/s.rrd"], ["no such predictions file"]),
    (["view", "{flows}", "-o", "{tmp}/s.txt"], ["ends in .rrd"]),
    (["view", "{flows}", "--video", "{tmp}/a.avi"], [".gif or an .mp4"]),
    (["view", "{data_log}", "-o", "{tmp}/s.rrd"], ["not a predictions file"]),
    (["view", "{text}", "-o", "{tmp}/s.rrd"], ["not an HDF5 file", "give the FLOWS.h5"]),
    (["view", "{flows}", "--data", "{tmp}", "--video", "{tmp}/a.gif"], ["no .h5"]),
])
def test_slips(flows, tmp_path, capsys, argv, words):
    data, path = flows
    log = next(data.glob("*.h5"))
    other = tmp_path / "other"
    other.mkdir()
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5\n")
    argv = [a.format(flows=path, tmp=other if "--data" in argv else tmp_path, data_log=log, text=text) for a in argv]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc in (1, 2) and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert all(w in err for w in words), err
    assert not list(tmp_path.glob("*.rrd")) and not list(tmp_path.glob("*.gif"))


def test_a_data_folder_that_is_gone_asks_for_data(flows, tmp_path, capsys):
    data, path = flows
    data.rename(data.with_name("moved"))
    rc = main(["view", str(path), "-o", str(tmp_path / "s.rrd")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and f"predicted from {data}, which is gone: pass --data" in err, err
    assert not (tmp_path / "s.rrd").exists()
