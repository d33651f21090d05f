"""``deltaflow label`` and the own-LiDAR path end to end: a folder of scans + poses →
``preprocess folder --self-supervised`` → ``train --preset deltaflow-teflow-cpu-small --init CKPT``."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from deltaflow.cli.main import main
from deltaflow.data import schema
from deltaflow.data.h5io import open_log

pytestmark = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("dufomap", "hdbscan")),
    reason="the selfsupervised extra (dufomap, hdbscan) is not installed: pip install -e '.[selfsupervised]'")


def test_label_command_labels_resumes_and_reports_bad_input(simulated_training_data, tmp_path, capsys):
    train = simulated_training_data / "train"
    assert main(["label", str(train), "--no-progress", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "5 sweeps" in out and "dynamic points" in out and "clusters" in out
    log = next(train.glob("*.h5"))
    with open_log(log) as r:
        assert all(r.has(ts, schema.SSL_DYNAMIC) and r.has(ts, schema.SSL_CLUSTER) for ts in r.timestamps)
        assert r.has(r.timestamps[0], schema.FLOW)             # the ground truth is kept
    assert main(["label", str(log), "--no-progress", "--threads", "1"]) == 0
    assert "already labelled" in capsys.readouterr().out
    assert main(["label", str(tmp_path / "nothing_here")]) == 1
    assert "nothing_here" in capsys.readouterr().err


def test_bad_sensor_origin_is_one_line(simulated_training_data, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["label", str(simulated_training_data / "train"), "--sensor-origin", "1,2"])
    assert exc.value.code == 2 and "X,Y,Z" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["label", str(simulated_training_data / "train"), "--resolution", "fine"])
    assert exc.value.code == 2 and "--resolution needs a number or 'auto'" in capsys.readouterr().err


@pytest.mark.slow
def test_finetune_on_own_scans_from_a_checkpoint(simulated_training_data, tmp_path, capsys):
    # a checkpoint to start from: one supervised step on the simulated logs
    rc = main(["train", "--preset", "deltaflow-cpu-small", "--data", str(simulated_training_data), "data.val=null",
               "data.num_workers=0", "train.max_steps=1", f"train.output_dir={tmp_path / 'runs'}",
               "train.run_name=base", "train.progress_bar=false"])
    assert rc == 0
    ckpt = tmp_path / "runs" / "base" / "checkpoints" / "last.ckpt"
    # "own" scans: the simulated sweeps as .npy files with a poses.txt, no labels at all
    scans = tmp_path / "scans"
    scans.mkdir()
    with open_log(next((simulated_training_data / "train").glob("*.h5"))) as r:
        lines = []
        for i, ts in enumerate(r.timestamps):
            np.save(scans / f"{i:06d}.npy", r.read(ts, schema.LIDAR))
            lines.append(" ".join(f"{v:.9f}" for v in r.read(ts, schema.POSE).ravel()))
    (scans / "poses.txt").write_text("\n".join(lines) + "\n")
    own = tmp_path / "own"
    (own / "train").mkdir(parents=True)
    capsys.readouterr()
    assert main(["preprocess", "folder", str(scans), str(own / "train"), "--self-supervised", "--no-progress"]) == 0
    assert "5 sweeps" in capsys.readouterr().out
    with open_log(own / "train" / "scans.h5") as r:
        assert not any(r.has(ts, schema.FLOW) for ts in r.timestamps)
        assert all(r.has(ts, schema.SSL_DYNAMIC) for ts in r.timestamps)
    rc = main(["train", "--preset", "deltaflow-teflow-cpu-small", "--data", str(own), "--init", str(ckpt),
               "train.max_steps=2", f"train.output_dir={tmp_path / 'runs'}", "train.run_name=own",
               "train.progress_bar=false"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "initialised deltaflow with the weights of" in out and "last checkpoint:" in out
    last = torch.load(tmp_path / "runs" / "own" / "checkpoints" / "last.ckpt", weights_only=False)
    base = torch.load(ckpt, weights_only=False)
    assert last["global_step"] == 2 and last["hyper_parameters"]["config"]["train"]["loss"]["name"] == "teflow"
    key = next(k for k in base["state_dict"] if k.endswith("weight") and base["state_dict"][k].dim() > 1)
    assert not torch.equal(last["state_dict"][key], base["state_dict"][key])   # it trained from the checkpoint


def test_preprocess_av2_self_supervised_labels_every_log(tmp_path, capsys):
    import json

    from deltaflow.sim import simulate_dataset
    from deltaflow.sim.presets import get_preset

    rig = get_preset("tiny")
    rig.lidar.units[0].translation_m = (0.2, 0.0, 1.9)        # not where AV2's up LiDAR sits
    simulate_dataset(tmp_path / "raw", num_logs=1, num_frames=3, seed=5, preset=rig, progress=False)
    rc = main(["preprocess", "av2", str(tmp_path / "raw"), str(tmp_path / "out"), "--self-supervised", "--no-progress"])
    assert rc == 0 and "3 sweeps" in capsys.readouterr().out
    with open_log(next((tmp_path / "out").glob("*.h5"))) as r:
        assert all(r.has(ts, schema.SSL_DYNAMIC) for ts in r.timestamps)
        assert r.has(r.timestamps[0], schema.FLOW)             # beside the ground truth
        # the rays start at the up LiDAR of the log's calibration (the preset's mounting), not at AV2's
        up = (0.2, 0.0, 1.9)
        assert np.allclose(r.attrs[schema.ATTR_SENSOR_ORIGIN], up)
        assert np.allclose(json.loads(r.attrs[schema.ATTR_SSL_OPTIONS])["sensor_origin_m"], up)
