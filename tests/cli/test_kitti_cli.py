"""``deltaflow simulate --format kitti`` → ``preprocess kitti`` → ``eval``: static EPE and moving IoU on
SemanticKITTI-style logs; the generic folder reader refusing KITTI's camera-frame poses in one line."""
import json

import numpy as np
import pytest

from deltaflow.cli.main import main


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kitti_cli")
    assert main(["simulate", str(tmp / "sequences"), "--format", "kitti", "--logs", "1", "--frames", "4",
                 "--no-progress"]) == 0
    assert main(["preprocess", "kitti", str(tmp / "sequences"), str(tmp / "h5"), "--no-progress"]) == 0
    return tmp


def test_preprocess_summary_and_resume(kitti, capsys):
    assert sorted(p.name for p in (kitti / "h5").iterdir()) == ["00.h5"]
    assert main(["preprocess", "kitti", str(kitti / "sequences"), str(kitti / "h5"), "--no-progress"]) == 0
    assert "00: already complete" in capsys.readouterr().out


def test_eval_prints_static_epe_and_moving_iou(kitti, capsys):
    out = kitti / "eval"
    assert main(["eval", str(kitti / "h5"), "--model", "ego-motion", "--index", "flow", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Moving IoU" in text and "0.5 m/s" in text
    m = json.loads((out / "eval.json").read_text())["moving"]
    # ego-motion flow: the static ground truth (to float32 rounding), and nothing predicted moving
    assert m["static_EPE"] < 1e-5 and m["TP"] == 0 and m["FP"] == 0 and m["IoU"] == 0.0 and m["moving_points"] > 0
    rows = (out / "eval.csv").read_text()
    assert "moving,IoU,,,0.0," in rows


def test_camera_frame_poses_through_the_folder_reader(kitti, tmp_path, capsys):
    seq = kitti / "sequences" / "00"
    rc = main(["preprocess", "folder", str(seq / "velodyne"), str(tmp_path / "o.h5"), "--poses",
               str(seq / "poses.txt"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "camera-frame poses" in err and "--trust-poses" in err
    assert not (tmp_path / "o.h5").exists()


def test_missing_calib_is_one_line(kitti, tmp_path, capsys):
    import shutil

    seq = tmp_path / "03"
    shutil.copytree(kitti / "sequences" / "00", seq)
    (seq / "calib.txt").unlink()
    rc = main(["preprocess", "kitti", str(seq), str(tmp_path / "o.h5"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and f"{seq / 'calib.txt'}: missing" in err
    assert np.all([not p.name.endswith(".h5") for p in tmp_path.iterdir()])
