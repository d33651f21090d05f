"""`deltaflow simulate --format waymo` → `deltaflow preprocess waymo` → `deltaflow eval` / `deltaflow train`."""
from __future__ import annotations

import json

import numpy as np
import pytest

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.data.h5io import open_log


@pytest.fixture(scope="module")
def waymo_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo_cli")
    assert main(["simulate", str(root / "raw"), "--format", "waymo", "--preset", "tiny", "--logs", "1",
                 "--frames", "4", "--seed", "3", "--no-progress"]) == 0
    assert main(["preprocess", "waymo", str(root / "raw"), str(root / "data" / "train"), "--no-progress"]) == 0
    return root


def test_simulate_and_preprocess(waymo_data, capsys):
    segs = sorted((waymo_data / "raw").glob("segment-*_with_camera_labels.tfrecord"))
    assert len(segs) == 1 and (waymo_data / "raw" / "maps" / segs[0].stem / "se2.json").is_file()
    manifest = json.loads((waymo_data / "raw" / "simulation.json").read_text())
    assert manifest["format"] == "waymo-open-v1.4-tfrecord" and manifest["preset"] == "tiny"
    with open_log(waymo_data / "data" / "train" / f"{segs[0].stem}.h5") as r:
        assert len(r.timestamps) == 4 and r.attrs["ground_method"] == "map"
        assert r.attrs[schema.ATTR_SOURCE].startswith("waymo-open-v1.4:")
        assert np.diff(r.timestamps).tolist() == [100_000] * 3          # keys are timestamp_micros
        assert r.has(r.timestamps[2], schema.FLOW) and not r.has(r.timestamps[3], schema.FLOW)
    # a rerun resumes: the segment file is kept, the output is skipped
    assert main(["simulate", str(waymo_data / "raw"), "--format", "waymo", "--preset", "tiny", "--logs", "1",
                 "--frames", "4", "--seed", "3", "--no-progress"]) == 0
    assert main(["preprocess", "waymo", str(waymo_data / "raw"), str(waymo_data / "data" / "train"),
                 "--no-progress"]) == 0
    assert "0 written, 1 already complete" in capsys.readouterr().out
    assert main(["simulate", str(waymo_data / "raw"), "--format", "waymo", "--preset", "tiny", "--logs", "1",
                 "--frames", "5", "--no-progress"]) == 1
    assert "different" in capsys.readouterr().err


def test_eval_on_waymo(waymo_data, tmp_path):
    data = waymo_data / "data" / "train"
    assert main(["eval", str(data), "--predictions", "flow", "--index", "flow", "--out", str(tmp_path / "gt"),
                 "--no-bucket-table"]) == 0
    res = json.loads((tmp_path / "gt" / "eval.json").read_text())
    assert res["threeway"]["mean"] == pytest.approx(0.0, abs=1e-7)
    assert main(["eval", str(data), "--model", "ego-motion", "--device", "cpu", "--index", "flow",
                 "--out", str(tmp_path / "ego"), "--no-bucket-table"]) == 0
    dyn = json.loads((tmp_path / "ego" / "eval.json").read_text())["bucketed"]["dynamic"]
    scored = [c for c in ("CAR", "PEDESTRIAN", "WHEELED_VRU") if dyn[c] is not None]   # classes with moving points
    assert "CAR" in scored and all(dyn[c] == pytest.approx(1.0, abs=1e-6) for c in scored)
    assert dyn["OTHER_VEHICLES"] is None   # Waymo's vehicles all map to REGULAR_VEHICLE (CAR)


@pytest.mark.slow
def test_train_on_waymo(waymo_data, tmp_path, capsys):
    rc = main(["train", "--preset", "deltaflow-cpu-small", "--data", str(waymo_data / "data"),
               "model.num_frames=2", "data.val=train", "data.val_index=flow", "data.num_workers=1",
               "data.batch_size=1", "train.max_epochs=1", f"train.output_dir={tmp_path / 'runs'}",
               "train.run_name=waymo", "train.progress_bar=false"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "best checkpoint:" in out and "val/dynamic_mean" in out
    assert (tmp_path / "runs" / "waymo" / "checkpoints" / "last.ckpt").is_file()


def test_waymo_preset_is_the_papers_grid_in_the_vehicle_frame():
    from deltaflow.train.config import load_run_config

    cfg = load_run_config("deltaflow-waymo")
    assert cfg.model.voxel_size == (0.2,) * 3 and cfg.model.num_frames == 5
    assert cfg.model.point_cloud_range == (-51.2, -51.2, -1.0, 51.2, 51.2, 5.4)   # ±3.2 m around the TOP height
    assert cfg.model.grid_size == (512, 512, 32)


def test_simulate_and_preprocess_the_v2_layout(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "raw"), "--format", "waymo-v2", "--preset", "tiny", "--logs", "1",
                 "--frames", "3", "--seed", "3", "--no-progress"]) == 0
    tags = sorted(p.name for p in (tmp_path / "raw").iterdir() if p.is_dir())
    assert tags == ["lidar", "lidar_box", "lidar_calibration", "lidar_flow", "lidar_pose", "maps", "vehicle_pose"]
    assert main(["preprocess", "waymo", str(tmp_path / "raw"), str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "frames: 3" in out and "ground: map" in out
    (h5,) = (tmp_path / "out").glob("*.h5")
    with open_log(h5) as r:
        assert r.attrs[schema.ATTR_SOURCE].startswith("waymo-open-v2:") and len(r.timestamps) == 3
