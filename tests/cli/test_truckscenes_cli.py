"""`deltaflow simulate --format truckscenes` then `deltaflow preprocess truckscenes`, end to end."""
import json

import h5py

from deltaflow.cli.main import main
from deltaflow.data import schema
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
        assert log.gt_options["box_flow"] == "reference"                # the default: the reference's rule
    assert main(["preprocess", "truckscenes", str(tmp_path / "root"), str(tmp_path / "next"), "--box-flow", "next-box",
                 "--no-progress"]) == 0
    (h5,) = (tmp_path / "next" / "train").glob("*.h5")
    with open_log(h5) as log:
        assert log.gt_options["box_flow"] == "next-box"
    with h5py.File(h5, "a") as f:      # as a file from before --box-flow: not taken for a reference-rule one
        options = json.loads(f.attrs[schema.ATTR_GT_OPTIONS])
        del options["box_flow"]
        f.attrs[schema.ATTR_GT_OPTIONS] = json.dumps(options)
    capsys.readouterr()
    assert main(["preprocess", "truckscenes", str(tmp_path / "root"), str(tmp_path / "next"), "--no-progress"]) == 0
    assert "1 written" in capsys.readouterr().out
    with open_log(h5) as log:
        assert log.gt_options["box_flow"] == "reference"
