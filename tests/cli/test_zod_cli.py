"""`deltaflow simulate --format zod` then `deltaflow preprocess zod`, end to end."""
from deltaflow.cli.main import main
from deltaflow.data.h5io import open_log


def test_simulate_then_preprocess(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "root"), "--format", "zod", "--logs", "1", "--frames", "6",
                 "--preset", "tiny", "--no-progress"]) == 0
    assert "next: deltaflow preprocess zod" in capsys.readouterr().out
    assert main(["preprocess", "zod", str(tmp_path / "root"), str(tmp_path / "h5"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "1 written" in out and "train all 6, train flow 0" in out
    (h5,) = (tmp_path / "h5" / "train").glob("*.h5")
    with open_log(h5) as log:
        assert len(log.timestamps) == 6 and abs(log.frame_interval_s - 0.1) < 1e-9
        assert log.attrs["coordinate_frame"] == "lidar" and log.gt_options["labels"] == "none"
        frame = log.read_frame(log.timestamps[0])
        assert set(frame["lidar_id"]) == {0} and "flow" not in frame and "ego_motion" in frame
    # the short-range LiDARs and the keyframe labels on request; a finished file is not taken for them
    assert main(["preprocess", "zod", str(tmp_path / "root"), str(tmp_path / "h5"), "--short-range-lidars",
                 "--labels", "keyframe", "--no-progress"]) == 0
    assert "1 written" in capsys.readouterr().out
    with open_log(h5) as log:
        assert set(log.read(log.timestamps[0], "lidar_id")) == {0, 1, 2}
        assert sum("flow" in log.read_frame(k) for k in log.timestamps) == 1
    assert main(["preprocess", "zod", str(tmp_path / "root"), str(tmp_path / "h5"), "--short-range-lidars",
                 "--labels", "keyframe", "--no-progress"]) == 0
    assert "1 already complete" in capsys.readouterr().out


def test_zod_version_is_not_another_formats(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "root"), "--format", "truckscenes", "--version", "mini"]) == 1
    assert "--version mini is not a version of --format truckscenes" in capsys.readouterr().err
