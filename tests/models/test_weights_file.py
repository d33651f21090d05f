"""Weights as data: safetensors files with the model config and provenance; bundled names."""
from __future__ import annotations

import json

import pytest
import torch

import deltaflow
from deltaflow.config import ConfigError
from deltaflow.models import bundled
from deltaflow.models.weights_file import FORMAT, WeightsFileError, read_weights, save_weights

PROVENANCE = {"name": "test", "recipe": {"command": "python x.py", "steps": 3}, "data": "nothing"}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return deltaflow.load("deltaflow-cpu-small", device="cpu")


def _randomise(model):
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p))
    return model


def test_round_trip_gives_the_same_tensors_and_provenance(model, tmp_path):
    _randomise(model)
    path = save_weights(model, tmp_path / "w.safetensors", PROVENANCE)
    back = deltaflow.load(path, device="cpu")
    assert back.weights.format == "deltaflow-weights" and back.weights.provenance == PROVENANCE
    assert back.config == model.config
    own, other = model.state_dict(), back.state_dict()
    assert own.keys() == other.keys()
    assert all(torch.equal(own[k], other[k]) for k in own)
    report = back.weights.report()
    assert "recipe: command python x.py, steps 3" in report and "data: nothing" in report


def test_overrides_apply_to_a_weights_file(model, tmp_path):
    path = save_weights(model, tmp_path / "w.safetensors", PROVENANCE)
    assert deltaflow.load(path, device="cpu", ego_precision="reference").config.ego_precision == "reference"


def test_truncated_and_corrupt_files_are_one_clear_error(model, tmp_path):
    path = save_weights(model, tmp_path / "w.safetensors", PROVENANCE)
    data = path.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsFileError, match="cut.safetensors: not a readable safetensors file"):
        deltaflow.load(cut, device="cpu")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(WeightsFileError, match="junk.safetensors"):
        read_weights(junk)


def test_a_safetensors_file_of_something_else_is_refused(tmp_path):
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"format": "pt"})
    with pytest.raises(WeightsFileError, match="not deltaflow weights .*'pt'"):
        read_weights(other)
    bad = tmp_path / "bad.safetensors"
    save_file({"w": torch.zeros(2)}, str(bad), metadata={"format": FORMAT, "model_config": "{nope"})
    with pytest.raises(WeightsFileError, match="not valid JSON"):
        read_weights(bad)


def test_weights_that_do_not_fit_their_config_name_the_keys(model, tmp_path):
    from safetensors.torch import save_file

    from deltaflow.models.checkpoint import CheckpointError

    path = tmp_path / "short.safetensors"
    state = {k: v.contiguous() for k, v in list(model.state_dict().items())[1:]}
    save_file(state, str(path), metadata={"format": FORMAT, "model_config": json.dumps(
        model.config.model_dump(mode="json")), "provenance": "{}"})
    with pytest.raises(CheckpointError, match=r"missing \(1\)"):
        deltaflow.load(path, device="cpu")


def test_bundled_name_loads_its_file(model, tmp_path, monkeypatch):
    save_weights(model, tmp_path / "deltaflow-sim.safetensors", PROVENANCE)
    monkeypatch.setattr(bundled, "weights_dir", lambda: tmp_path)
    loaded = deltaflow.load("deltaflow-sim", device="cpu")
    assert loaded.weights.format == "bundled" and loaded.weights.path == tmp_path / "deltaflow-sim.safetensors"
    assert "weights bundled with deltaflow" in loaded.weights.report()
    assert bundled.available_bundled() == ["deltaflow-sim"]


def test_missing_bundled_file_says_how_it_is_made(tmp_path, monkeypatch):
    monkeypatch.setattr(bundled, "weights_dir", lambda: tmp_path)
    with pytest.raises(ConfigError, match="bundled weights are not in this build .*benchmarks/pretrain.py"):
        deltaflow.load("deltaflow-sim", device="cpu")


def test_save_refuses_another_suffix(model, tmp_path):
    with pytest.raises(ValueError, match="ends in .safetensors"):
        save_weights(model, tmp_path / "w.pt", PROVENANCE)
