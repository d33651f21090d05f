"""``deltaflow train`` resumes, refuses and starts: every edge case ends in a training that continues
exactly, or in one line naming the file and the fix, before anything is written."""
from __future__ import annotations

import lightning  # noqa: F401  imported at collection: its log handler then writes to pytest's streams
import numpy as np
import pytest
import torch
import yaml

from deltaflow.cli.main import main
from tests.train.doubles import TINY_MODEL, TinyConfig, TinyFlow

TRAIN = dict(accelerator="cpu", devices=1, max_epochs=1, lr=1e-2, min_lr=1e-3, warmup_epochs=0.5,
             progress_bar=False, log_every_n_steps=1, save_top_k=1)


@pytest.fixture
def preset(tmp_path):
    """A preset file training the tiny test model (two frames) on the simulated log, no validation."""
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump({
        "model": TINY_MODEL, "data": {"val": None, "batch_size": 1, "num_workers": 0},
        "train": {**TRAIN, "output_dir": str(tmp_path / "runs")},
    }))
    return path


def _train(preset, data, run="a", *overrides, resume=None, init=None):
    options = [*(["--resume", str(resume)] if resume else []), *(["--init", str(init)] if init else [])]
    return main(["train", "--preset", str(preset), "--data", str(data), *options, f"train.run_name={run}",
                 *overrides])


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deltaflow train: error: "), err
    return err[0]


def _last(tmp_path, run="a"):
    return tmp_path / "runs" / run / "checkpoints" / "last.ckpt"


def _trained_run(preset, data, capsys, *extra):
    assert _train(preset, data, "a", *extra) == 0
    capsys.readouterr()


# --- refused before training: nothing written -------------------------------------------------
def test_resume_of_a_deltaflow_model_file_says_weights_only_and_names_init(preset, simulated_training_data,
                                                                         tmp_path, capsys):
    from deltaflow.models.checkpoint import save_checkpoint

    weights = save_checkpoint(TinyFlow(TinyConfig()), tmp_path / "tiny.pt")
    assert _train(preset, simulated_training_data, "a", resume=str(weights)) == 1
    line = _one_line_error(capsys)
    assert f"{weights} is a deltaflow model file: it holds weights only" in line
    assert f"--init {weights}" in line
    assert not (tmp_path / "runs").exists()


def test_resume_of_a_reference_checkpoint_says_weights_only(preset, simulated_training_data, tmp_path, capsys):
    ref = tmp_path / "reference.ckpt"
    torch.save({"epoch": 20, "global_step": 9000, "state_dict": {"model.w": torch.zeros(1)}, "loops": {},
                "optimizer_states": [], "hyper_parameters": {"cfg": {"model": {"name": "deltaflow"}}}}, ref)
    assert _train(preset, simulated_training_data, "a", resume=str(ref)) == 1
    line = _one_line_error(capsys)
    assert f"{ref} is an OpenSceneFlow reference checkpoint" in line and f"--init {ref}" in line
    assert not (tmp_path / "runs").exists()


def test_resume_of_a_missing_or_unreadable_file(preset, simulated_training_data, tmp_path, capsys):
    assert _train(preset, simulated_training_data, "a", resume=str(tmp_path / "nope.ckpt")) == 1
    assert f"checkpoint {tmp_path / 'nope.ckpt'} does not exist" in _one_line_error(capsys)
    garbage = tmp_path / "cut.ckpt"
    garbage.write_bytes(b"PK\x03\x04 truncated")
    assert _train(preset, simulated_training_data, "a", resume=str(garbage)) == 1
    assert f"{garbage}: not a readable PyTorch checkpoint" in _one_line_error(capsys)
    assert not (tmp_path / "runs").exists()


def test_resume_past_max_steps_into_a_new_folder_says_nothing_left(preset, simulated_training_data, tmp_path,
                                                                   capsys):
    _trained_run(preset, simulated_training_data, capsys, "train.max_steps=3", "train.max_epochs=5")
    assert _train(preset, simulated_training_data, "b", "train.max_steps=2", "train.max_epochs=5",
                  resume=_last(tmp_path)) == 1
    line = _one_line_error(capsys)
    assert f"nothing left to train: {_last(tmp_path)} is at step 3 and train.max_steps=2" in line
    assert "raise train.max_steps above 3" in line
    assert not (tmp_path / "runs" / "b").exists()


def test_resume_past_max_epochs_into_a_new_folder_says_nothing_left(preset, simulated_training_data, tmp_path,
                                                                    capsys):
    _trained_run(preset, simulated_training_data, capsys)
    assert _train(preset, simulated_training_data, "b", resume=str(_last(tmp_path))) == 1
    line = _one_line_error(capsys)
    assert "nothing left to train" in line and "1 complete epoch and train.max_epochs=1" in line
    assert "raise train.max_epochs above 1" in line
    assert not (tmp_path / "runs" / "b").exists()


def test_resume_last_of_a_complete_run_says_so_and_succeeds(preset, simulated_training_data, tmp_path, capsys):
    _trained_run(preset, simulated_training_data, capsys)
    before = _last(tmp_path).read_bytes()
    assert _train(preset, simulated_training_data, "a", resume="last") == 0   # e.g. a rerun demo
    out = capsys.readouterr().out
    assert "nothing left to train" in out and "raise train.max_epochs above 1" in out
    assert _last(tmp_path).read_bytes() == before


def test_resume_with_another_model_config_names_the_keys(preset, simulated_training_data, tmp_path, capsys):
    _trained_run(preset, simulated_training_data, capsys)
    before = _last(tmp_path).read_bytes()
    assert _train(preset, simulated_training_data, "a", "model.num_frames=3", "train.max_epochs=2",
                  resume="last") == 1
    line = _one_line_error(capsys)
    assert "another model config than this run's (model.num_frames: checkpoint 2, this run 3)" in line
    assert "model.num_frames=2" in line
    assert _last(tmp_path).read_bytes() == before


def test_resume_with_another_seed_is_refused(preset, simulated_training_data, tmp_path, capsys):
    _trained_run(preset, simulated_training_data, capsys)
    assert _train(preset, simulated_training_data, "a", "train.seed=7", "train.max_epochs=2",
                  resume="last") == 1
    assert "train.seed=42, this run has train.seed=7" in _one_line_error(capsys)


def test_resume_with_another_recipe_or_data_is_refused(preset, simulated_training_data, tmp_path, capsys):
    _trained_run(preset, simulated_training_data, capsys)
    before = _last(tmp_path).read_bytes()
    assert _train(preset, simulated_training_data, "a", "data.train=other", "train.max_epochs=2",
                  resume="last") == 1
    line = _one_line_error(capsys)
    assert "was trained with data.train=train (this run: other)" in line and "--init" in line
    assert _last(tmp_path).read_bytes() == before


def test_fresh_start_in_a_run_folder_with_a_training_is_refused(preset, simulated_training_data, tmp_path, capsys):
    _trained_run(preset, simulated_training_data, capsys)
    before = _last(tmp_path).read_bytes()
    assert _train(preset, simulated_training_data, "a") == 1
    line = _one_line_error(capsys)
    assert f"already holds a training ({_last(tmp_path)})" in line and "--resume last" in line
    # nor may another run's checkpoint be resumed over it
    assert _train(preset, simulated_training_data, "b", "train.max_epochs=3") == 0
    assert _train(preset, simulated_training_data, "a", resume=str(_last(tmp_path, "b"))) == 1
    assert "would overwrite" in _one_line_error(capsys)
    assert _last(tmp_path).read_bytes() == before


def test_resume_last_without_a_checkpoint_starts_fresh_and_says_so(preset, simulated_training_data, tmp_path,
                                                                   capsys):
    assert _train(preset, simulated_training_data, "a", resume="last") == 0
    out = capsys.readouterr().out
    assert f"no {_last(tmp_path)} yet: starting a fresh training" in out
    assert torch.load(_last(tmp_path), weights_only=False)["global_step"] == 4


def test_labels_missing_from_the_logs_are_named(preset, simulated_training_data, tmp_path, capsys):
    from deltaflow.data.folder import preprocess_folder

    frames = tmp_path / "scans"
    frames.mkdir()
    rng = np.random.default_rng(0)
    poses = np.repeat(np.eye(4)[None], 4, axis=0)
    for i in range(4):
        np.save(frames / f"{i}.npy", rng.uniform(-20, 20, (200, 3)).astype(np.float32))
        poses[i, 0, 3] = 0.5 * i
    np.save(frames / "poses.npy", poses)
    preprocess_folder(frames, tmp_path / "unlabelled" / "train" / "scans.h5", ground="none", progress=False)
    assert _train(preset, tmp_path / "unlabelled") == 1
    line = _one_line_error(capsys)
    assert f"{tmp_path / 'unlabelled' / 'train'}: no ground-truth flow in its 1 log(s) (4 frames)" in line
    assert not (tmp_path / "runs").exists()
    # mixed with labelled logs: the index of every frame is refused, the labelled frames train
    (simulated_training_data / "train" / "scans.h5").write_bytes((tmp_path / "unlabelled" / "train" / "scans.h5")
                                                                 .read_bytes())
    assert _train(preset, simulated_training_data, "a", "data.train_index=all") == 1
    assert "3 of the 7 frames of data.train_index=all have no ground-truth flow" in _one_line_error(capsys)
    assert _train(preset, simulated_training_data, "a") == 0


# --- --init: a new training from weights ------------------------------------------------------
def test_init_starts_a_new_training_from_the_weights(preset, simulated_training_data, tmp_path, capsys):
    from deltaflow.models.checkpoint import save_checkpoint
    from deltaflow.train.config import load_run_config
    from deltaflow.train.module import SceneFlowModule
    from deltaflow.train.checkpoints import load_init_weights

    torch.manual_seed(3)
    weights = save_checkpoint(TinyFlow(TinyConfig()), tmp_path / "tiny.pt")
    module = SceneFlowModule(load_run_config(preset))
    load_init_weights(module, weights)
    saved = torch.load(weights, weights_only=False)["state_dict"]
    assert all(torch.equal(module.model.state_dict()[k], v) for k, v in saved.items())

    assert _train(preset, simulated_training_data, "a", init=str(weights)) == 0
    assert f"initialised tiny_test with the weights of {weights} (deltaflow checkpoint)" in capsys.readouterr().out
    assert torch.load(_last(tmp_path), weights_only=False)["global_step"] == 4   # a new schedule from step 0
    # a trained run's checkpoint initialises another run too
    assert _train(preset, simulated_training_data, "b", init=str(_last(tmp_path))) == 0
    capsys.readouterr()


def test_init_from_a_weights_file_and_from_bundled_weights(preset, simulated_training_data, tmp_path, capsys,
                                                           monkeypatch):
    from deltaflow.models import bundled
    from deltaflow.models.weights_file import save_weights
    from deltaflow.train.checkpoints import load_init_weights
    from deltaflow.train.config import load_run_config
    from deltaflow.train.module import SceneFlowModule

    torch.manual_seed(4)
    tiny = TinyFlow(TinyConfig())
    path = save_weights(tiny, tmp_path / "deltaflow-sim.safetensors", {"name": "tiny"})
    module = SceneFlowModule(load_run_config(preset))
    assert "(weights file checkpoint)" in load_init_weights(module, path)
    assert all(torch.equal(module.model.state_dict()[k], v) for k, v in tiny.state_dict().items())
    monkeypatch.setattr(bundled, "weights_dir", lambda: tmp_path)
    assert _train(preset, simulated_training_data, "a", init="deltaflow-sim") == 0
    assert f"initialised tiny_test with the weights of {path}" in capsys.readouterr().out
    monkeypatch.setattr(bundled, "weights_dir", lambda: tmp_path / "none")
    assert _train(preset, simulated_training_data, "b", init="deltaflow-sim") == 1
    assert "--init deltaflow-sim: its bundled weights are not in this build" in _one_line_error(capsys)


def test_init_with_another_model_is_refused(preset, simulated_training_data, tmp_path, capsys):
    from deltaflow.models.checkpoint import save_checkpoint
    from deltaflow.models.networks.ego_motion import EgoMotionConfig, EgoMotionFlow

    other = save_checkpoint(EgoMotionFlow(EgoMotionConfig()), tmp_path / "ego.pt")
    assert _train(preset, simulated_training_data, "a", init=str(other)) == 1
    assert f"--init {other}: it holds model 'ego-motion' and this run trains 'tiny_test'" in _one_line_error(capsys)
    assert not (tmp_path / "runs").exists()
    with pytest.raises(SystemExit):   # argparse: one or the other
        _train(preset, simulated_training_data, "a", init=str(other), resume="last")
    assert "not allowed with argument" in capsys.readouterr().err


def test_a_reference_checkpoint_initialises_a_run_but_does_not_resume(fixtures_dir, tmp_path):
    from deltaflow.models.checkpoint import CheckpointError, read_checkpoint, split_checkpoint
    from deltaflow.train.config import build_run_config
    from deltaflow.train.module import SceneFlowModule
    from deltaflow.train.checkpoints import check_resume, load_init_weights

    ref = fixtures_dir / "deltaflow_small_5f" / "reference.ckpt"
    contents = split_checkpoint(read_checkpoint(ref), ref)
    cfg = build_run_config({"model": contents.config, "train": {"output_dir": str(tmp_path)}})
    module = SceneFlowModule(cfg)
    assert "(reference checkpoint)" in load_init_weights(module, ref)
    assert all(torch.equal(module.model.state_dict()[k], v) for k, v in contents.state.items())
    with pytest.raises(ValueError, match=f"{ref} is an OpenSceneFlow reference checkpoint.*--init {ref}"):
        check_resume(cfg, ref)
    wider = build_run_config({"model": {**contents.config, "planes": [16, 16, 32, 32, 64, 64, 32, 32, 32, 16]}})
    with pytest.raises(CheckpointError, match=r"config differs \(model.planes: checkpoint \[16, 16, 32.*set "
                                              r"model.planes=\[16,16,32,32,64,64,32,32,16,16\]"):
        load_init_weights(SceneFlowModule(wider), ref)
