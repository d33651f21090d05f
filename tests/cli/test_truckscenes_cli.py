"""`deltaflow simulate --format truckscenes` then `deltaflow preprocess truckscenes`, end to end."""
from deltaflow.cli.main import main
from deltaflow.data.h5io import open_log


def test_simulate_then_preprocess(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "root"), "--format", "truckscenes", "--logs", "1", "--frames", "6",
                 "--preset", "tiny", "--no-progress"]) == 0
    assert "next: deltaflow preprocess truckscenes" in capsys.readouterr().out
    assert main(["preprocess", "truckscenes", str(tmp_path / "root"), str(tmp_path / "h5"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "1 written" in out and "train flow 1" in out
    (h5,) = (tmp_path / "h5" / "train").glob("*.h5")
    with open_log(h5) as log:
        assert len(log.timestamps) == 6 and log.frame_interval_s == 0.1
        assert set(log.read(log.timestamps[0], "lidar_id")) == {0, 1}
