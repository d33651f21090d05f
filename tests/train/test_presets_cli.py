"""Presets validate section by section; overrides and unknown keys; the train command line."""
import json

import pytest

from deltaflow.cli.main import main
from deltaflow.config import ConfigError, list_presets, load_preset_dict
from deltaflow.models.networks.deltaflow import DeltaFlowConfig
from deltaflow.train.config import load_run_config


@pytest.mark.parametrize("preset", list_presets())
def test_every_preset_validates(preset):
    cfg = load_run_config(preset)
    assert cfg.preset == preset and cfg.model.name


@pytest.mark.parametrize("preset", ["deltaflow-av2-leaderboard", "deltaflow-local", "deltaflow-cpu-small"])
def test_deltaflow_presets_use_the_paper_loss(preset):
    assert preset in list_presets()
    cfg = load_run_config(preset)
    assert cfg.train.loss.name == "deltaflow" and not cfg.train.loss.reference_variant
    assert cfg.train.gradient_clip == 5.0


def test_paper_recipes():
    lb = load_run_config("deltaflow-av2-leaderboard")
    assert (lb.train.lr, lb.train.min_lr, lb.train.lr_schedule, lb.train.warmup_epochs) == (2e-3, 2e-4, "cosine", 2)
    assert lb.model.voxel_size == (0.15,) * 3 and lb.model.num_frames == 5 and lb.model.decay_factor == 0.4
    local = load_run_config("deltaflow-local")
    assert (local.train.lr, local.train.lr_schedule, local.train.max_epochs) == (4e-3, "constant", 15)
    assert local.model.point_cloud_range == (-51.2, -51.2, -3.2, 51.2, 51.2, 3.2)


def test_cpu_small_grid_is_divisible_by_16():
    model = load_run_config("deltaflow-cpu-small").model
    assert isinstance(model, DeltaFlowConfig) and model.grid_size == (384, 384, 32)
    assert all(n % 16 == 0 for n in model.grid_size)
    assert not model.allow_indivisible_grid and "allow_indivisible_grid" not in load_preset_dict("deltaflow-cpu-small")["model"]


def test_dotted_overrides_and_unknown_keys():
    cfg = load_run_config("deltaflow-cpu-small", ["train.lr=1e-3", "model.num_frames=2", "train.loss.name=deflow",
                                                  "data.augment=null"])
    assert cfg.train.lr == 1e-3 and cfg.model.num_frames == 2 and cfg.train.loss.name == "deflow"
    assert cfg.data.augment is None
    with pytest.raises(ConfigError, match="lrr: unknown key"):
        load_run_config("deltaflow-cpu-small", ["train.lrr=1"])
    with pytest.raises(ConfigError, match="valid keys: flip_x_p"):
        load_run_config("deltaflow-cpu-small", ["data.augment.flip=0.5"])
    with pytest.raises(ConfigError, match="unknown section"):
        load_run_config("deltaflow-cpu-small", ["optim.lr=1"])
    with pytest.raises(ConfigError, match="min_lr"):
        load_run_config("deltaflow-cpu-small", ["train.min_lr=0.1"])
    with pytest.raises(ConfigError, match="divisible by 16"):
        load_run_config("deltaflow-cpu-small", ["model.point_cloud_range=[-38.4,-38.4,-3.2,38.4,38.4,3.6]"])


def test_cli_prints_resolved_config(capsys):
    assert main(["train", "--preset", "deltaflow-cpu-small", "--print-config", "train.seed=7"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["train"]["seed"] == 7 and cfg["model"]["num_frames"] == 5


def test_cli_errors_are_one_line_messages(capsys, tmp_path):
    assert main(["train", "--preset", "deltaflow-cpu-small", "train.nope=1"]) == 1
    assert "nope: unknown key" in capsys.readouterr().err
    assert main(["train", "--preset", "deltaflow-cpu-small"]) == 1
    assert "--data DIR is required" in capsys.readouterr().err
    assert main(["train", "--preset", "deltaflow-cpu-small", "--data", str(tmp_path)]) == 1
    assert f"{tmp_path / 'train'} does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("preset", ["nsfp", "ego-motion"])
def test_weightless_models_are_refused_with_a_hint(preset):
    from deltaflow.config import ConfigError, load_preset_dict
    from deltaflow.train.module import SceneFlowModule

    with pytest.raises(ConfigError, match="no trainable weights.*deltaflow eval DATA --model"):
        SceneFlowModule({"model": load_preset_dict(preset)["model"]})
