"""``deltaflow simulate --format nuscenes`` → ``preprocess nuscenes`` → ``eval`` and ``train`` on the result."""
import json

import pytest

from deltaflow.cli.main import main


@pytest.fixture(scope="module")
def nus_data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nus_cli")
    assert main(["simulate", str(tmp / "root"), "--format", "nuscenes", "--preset", "tiny", "--logs", "2",
                 "--frames", "21", "--no-progress"]) == 0
    assert main(["preprocess", "nuscenes", str(tmp / "root"), str(tmp / "h5"), "--version", "v1.0-mini",
                 "--workers", "2", "--no-progress"]) == 0
    return tmp


def test_simulate_and_preprocess_write_both_official_splits(nus_data, capsys):
    assert sorted(p.relative_to(nus_data / "h5").as_posix() for p in (nus_data / "h5").rglob("*.h5")) == [
        "train/scene-0061.h5", "val/scene-0103.h5"]
    for split in ("train", "val"):
        assert (nus_data / "h5" / split / "index_flow.pkl").is_file()
    # A second run finds both scenes complete.
    assert main(["preprocess", "nuscenes", str(nus_data / "root"), str(nus_data / "h5"), "--version", "v1.0-mini",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "0 written, 2 already complete" in out


def test_eval_of_the_ego_motion_on_nuscenes(nus_data, capsys):
    out = nus_data / "eval"
    assert main(["eval", str(nus_data / "h5" / "val"), "--model", "ego-motion", "--out", str(out)]) == 0
    res = json.loads((out / "eval.json").read_text())
    assert res["num_frames"] == 2 and res["mask_kinds"] == ["eval_mask"]     # the labelled keyframes 0 and 10
    dyn = res["bucketed"]["dynamic"]
    assert abs(dyn["mean"] - 1.0) < 1e-6                                      # ego motion scores exactly 1
    assert res["threeway"]["BS"] < 1e-9 and res["threeway"]["FD"] > 0.05
    assert "Bucket-normalized EPE" in capsys.readouterr().out


@pytest.mark.slow
def test_train_with_the_nuscenes_preset(nus_data, capsys):
    rc = main(["train", "--preset", "deltaflow-nuscenes", "--data", str(nus_data / "h5"), "model.num_frames=3",
               "model.planes=[16,16,16,16,16,16,16,16,16,16]", "model.num_layer=[1,1,1,1,1,1,1,1,1]",
               "model.point_cloud_range=[-25.6,-25.6,-1.4,25.6,25.6,5.0]", "data.num_workers=0", "data.batch_size=1",
               "train.max_epochs=1", "train.accelerator=cpu", "train.devices=1", "train.sync_batchnorm=false",
               f"train.output_dir={nus_data / 'runs'}", "train.run_name=nus", "train.progress_bar=false"])
    assert rc == 0
    assert "best checkpoint:" in capsys.readouterr().out
    assert (nus_data / "runs" / "nus" / "checkpoints" / "last.ckpt").is_file()
