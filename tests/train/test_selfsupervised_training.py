"""Self-supervised training (SeFlow / TeFlow presets): no ground-truth flow is read for training,
validation scores ground truth only where it exists, and the refusals say what to run."""
from __future__ import annotations

import importlib.util
import shutil

import h5py
import pytest
import torch

from deltaflow.cli.main import main
from deltaflow.data import schema

pytestmark = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("dufomap", "hdbscan")),
    reason="the selfsupervised extra (dufomap, hdbscan) is not installed: pip install -e '.[selfsupervised]'")

FLOW_DATASETS = (schema.FLOW, schema.FLOW_IS_VALID, schema.FLOW_CATEGORY, schema.FLOW_INSTANCE, schema.EVAL_MASK)


def strip_ground_truth(folder):
    """Delete every ground-truth flow dataset of the logs (what unlabelled logs look like)."""
    for path in folder.glob("*.h5"):
        with h5py.File(path, "r+") as h5:
            for key in h5:
                for name in FLOW_DATASETS:
                    if name in h5[key]:
                        del h5[key][name]


def _train(tmp_path, data, preset, *extra):
    return main(["train", "--preset", preset, "--data", str(data), "data.num_workers=0", "data.batch_size=1",
                 "train.max_steps=2", f"train.output_dir={tmp_path / 'runs'}", "train.run_name=ssl",
                 "train.progress_bar=false", *extra])


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["deltaflow-teflow-cpu-small", "deltaflow-seflow-cpu-small"])
def test_training_without_ground_truth_and_validation_where_it_exists(tmp_path, capsys, simulated_training_data,
                                                                     preset):
    data = simulated_training_data
    shutil.copytree(data / "train", data / "val")          # val keeps its ground truth
    assert main(["label", str(data / "train"), "--no-progress"]) == 0
    strip_ground_truth(data / "train")
    with h5py.File(next((data / "train").glob("*.h5")), "r") as h5:
        assert not any(schema.FLOW in h5[k] for k in h5) and all(schema.SSL_DYNAMIC in h5[k] for k in h5)
    # one epoch (validation runs at its end): the 4 frames with a labelled successor, batch 1
    rc = _train(tmp_path, data, preset, "data.val=val", "data.val_index=flow", "model.num_frames=3",
                "train.max_steps=-1", "train.max_epochs=1")
    assert rc == 0
    out = capsys.readouterr().out
    assert "best checkpoint:" in out and "val/dynamic_mean" in out     # validated on the ground truth of val
    last = torch.load(tmp_path / "runs" / "ssl" / "checkpoints" / "last.ckpt", weights_only=False)
    assert last["global_step"] == 4
    assert last["hyper_parameters"]["config"]["train"]["loss"]["name"] == preset.split("-")[1]


@pytest.mark.slow
def test_seflowpp_trains_on_labelled_logs(tmp_path, capsys, simulated_training_data):
    data = simulated_training_data
    assert main(["label", str(data / "train"), "--no-progress"]) == 0
    strip_ground_truth(data / "train")
    assert _train(tmp_path, data, "deltaflow-teflow-cpu-small", "train.loss.name=seflowpp", "model.num_frames=3") == 0
    last = torch.load(tmp_path / "runs" / "ssl" / "checkpoints" / "last.ckpt", weights_only=False)
    assert last["global_step"] == 2 and last["hyper_parameters"]["config"]["train"]["loss"]["name"] == "seflowpp"


def test_validation_split_without_ground_truth_is_skipped(tmp_path, capsys, simulated_training_data):
    data = simulated_training_data
    assert main(["label", str(data / "train"), "--no-progress"]) == 0
    strip_ground_truth(data / "train")
    shutil.copytree(data / "train", data / "val")
    assert _train(tmp_path, data, "deltaflow-teflow-cpu-small", "data.val=val", "model.num_frames=2",
                  "train.max_steps=-1", "train.max_epochs=1") == 0
    out = capsys.readouterr().out
    assert "best checkpoint:" not in out and "last checkpoint:" in out


def test_unlabelled_logs_are_refused_with_the_command_to_run(tmp_path, capsys, simulated_training_data):
    rc = _train(tmp_path, simulated_training_data, "deltaflow-teflow-cpu-small")
    err = capsys.readouterr().err
    assert rc == 1 and "no self-supervision labels" in err and "deltaflow label" in err
    assert not (tmp_path / "runs").exists()


def test_a_folder_with_some_logs_unlabelled_is_refused(tmp_path, capsys, simulated_training_data):
    data = simulated_training_data
    assert main(["label", str(data / "train"), "--no-progress"]) == 0
    log = next((data / "train").glob("*.h5"))
    shutil.copy(log, data / "train" / "second.h5")
    with h5py.File(data / "train" / "second.h5", "r+") as h5:     # the second log: never labelled
        for key in h5:
            for name in (schema.SSL_DYNAMIC, schema.SSL_CLUSTER):
                if name in h5[key]:
                    del h5[key][name]
    rc = _train(tmp_path, data, "deltaflow-teflow-cpu-small")
    err = capsys.readouterr().err
    assert rc == 1 and "1 of its 2 logs have no self-supervision labels (second)" in err and "deltaflow label" in err


def test_the_self_supervised_dataset_reads_no_ground_truth(simulated_training_data):
    from deltaflow.data.dataset import SceneFlowDataset, collate
    from deltaflow.data.h5io import LogReader

    main(["label", str(simulated_training_data / "train"), "--no-progress"])
    ds = SceneFlowDataset(simulated_training_data / "train", 3, index="ssl", self_supervised=True)
    read = []
    original = LogReader.read

    def spy(self, ts, name):
        read.append(name)
        return original(self, ts, name)

    LogReader.read = spy
    try:
        batch = collate([ds[0], ds[1]])
    finally:
        LogReader.read = original
    assert batch.labels is None and not set(read) & set(FLOW_DATASETS)
    assert len(batch.frames.dynamic) == 3 and batch.frames.cluster[0].dtype == torch.int64
    assert all(len(d) == len(p) for d, p in zip(batch.frames.dynamic, batch.frames.points))


def test_presets_hold_the_recipes():
    from deltaflow.train.config import load_run_config

    se = load_run_config("deltaflow-seflow-av2")
    te = load_run_config("deltaflow-teflow-av2")
    small = load_run_config("deltaflow-teflow-cpu-small")
    for cfg in (se, te, small):
        assert cfg.data.train_index == "ssl" and cfg.model.num_frames == 5
    w = se.train.loss.self_supervised
    assert se.train.loss.name == "seflow" and (w.chamfer_weight, w.dynamic_chamfer_weight, w.static_weight,
                                                w.cluster_weight, w.chamfer_cap_m) == (1.0, 1.0, 1.0, 1.0, 2.0)
    assert (se.train.lr, se.train.lr_schedule, se.train.max_epochs) == (2e-4, "constant", 9)
    assert te.train.loss.name == "teflow" and te.model.voxel_size == (0.15,) * 3
    wt = te.train.loss.self_supervised
    assert (wt.chamfer_weight, wt.dynamic_chamfer_weight, wt.static_weight, wt.cluster_weight) == (1.0,) * 4
    assert (te.train.lr, te.train.lr_schedule, te.train.lr_step_epochs, te.train.lr_step_gamma,
            te.train.max_epochs) == (2e-3, "step", 9, 0.5, 15)
    assert small.train.loss.name == "teflow" and small.data.val is None and small.train.accelerator == "cpu"
    # the CPU presets: a short warm-up (a 30-minute run is under two epochs), the cluster terms doubled,
    # the other weights the references'
    small_se = load_run_config("deltaflow-seflow-cpu-small")
    assert small.train.warmup_epochs == small_se.train.warmup_epochs == 0.05
    for cfg in (small, small_se):
        w = cfg.train.loss.self_supervised
        assert (w.chamfer_weight, w.dynamic_chamfer_weight, w.static_weight, w.cluster_weight) == (1.0, 1.0, 1.0, 2.0)


def test_loss_and_index_must_agree():
    from deltaflow.config import ConfigError
    from deltaflow.train.config import load_run_config

    with pytest.raises(ConfigError, match="data.train_index=ssl"):
        load_run_config("deltaflow-cpu-small", ["train.loss.name=teflow"])
    with pytest.raises(ConfigError, match="train.loss.name=deltaflow with data.train_index=ssl"):
        load_run_config("deltaflow-teflow-cpu-small", ["train.loss.name=deltaflow"])
    # SeFlow++ checks motion backwards against P_t−2: a two-frame model cannot train with it
    with pytest.raises(ConfigError, match="seflowpp checks each motion backwards.*num_frames ≥ 3, got 2"):
        load_run_config("deltaflow-teflow-cpu-small", ["train.loss.name=seflowpp", "model.num_frames=2"])
    cfg = load_run_config("seflowpp-local")
    assert cfg.model.name == "deflowpp" and cfg.model.num_frames == 3 and cfg.train.loss.name == "seflowpp"
    # weights are typed: an unknown key is an error naming it
    with pytest.raises(ConfigError, match="self_supervised.chamfer_wieght: unknown key"):
        load_run_config("deltaflow-teflow-cpu-small", ["train.loss.self_supervised.chamfer_wieght=2"])
