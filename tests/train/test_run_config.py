"""The run config's sections are typed objects, validated once; checkpoints keep the plain dict."""
from __future__ import annotations

import json

import pytest

from deltaflow.config import ConfigError
from deltaflow.data.augment import AugmentConfig
from deltaflow.models.networks.deltaflow import DeltaFlowConfig
from deltaflow.train.config import RunConfig, load_run_config


def test_model_and_augment_are_typed_and_dump_to_plain_dicts():
    cfg = load_run_config("deltaflow-cpu-small", ["model.num_frames=3", "data.augment.flip_y_p=0.5"])
    assert isinstance(cfg.model, DeltaFlowConfig) and cfg.model.num_frames == 3
    assert isinstance(cfg.data.augment, AugmentConfig) and cfg.data.augment.flip_y_p == 0.5
    d = cfg.to_dict()
    assert json.loads(json.dumps(d)) == d                       # plain data: what hyper_parameters keep
    assert d["model"]["name"] == "deltaflow" and d["model"]["num_frames"] == 3
    assert d["model"]["ego_precision"] == "float64"            # defaults resolved: the checkpoint says them
    assert d["data"]["augment"]["flip_y_p"] == 0.5
    assert RunConfig.from_dict(d) == cfg and RunConfig.model_validate(d) == cfg
    assert load_run_config("deltaflow-cpu-small", ["data.augment=null"]).to_dict()["data"]["augment"] is None


def test_the_model_section_is_validated_once(monkeypatch):
    import deltaflow.models.registry as registry
    from deltaflow.train.module import SceneFlowModule

    calls = []
    real = registry.build_config
    monkeypatch.setattr(registry, "build_config", lambda data: calls.append(data) or real(data))
    cfg = load_run_config("deltaflow-cpu-small", ["model.num_frames=2"])
    assert len(calls) == 1
    module = SceneFlowModule(cfg)                              # the validated object, not again
    assert len(calls) == 1 and module.run_config is cfg and module.model.config is cfg.model
    assert module.hparams["config"] == cfg.to_dict()          # the checkpoint's plain dict
    SceneFlowModule(cfg.to_dict())                              # a checkpoint's dict: validated on reading
    assert len(calls) == 2


def test_unknown_keys_and_impossible_values_stay_errors_with_a_hint():
    with pytest.raises(ConfigError, match=r"data.augment configuration:\n  flip_x_p: Input should be less than"):
        load_run_config("deltaflow-cpu-small", ["data.augment.flip_x_p=2"])
    with pytest.raises(ConfigError, match="height_offset_range_m must be"):
        load_run_config("deltaflow-cpu-small", ["data.augment.height_offset_range_m=[2,1]"])
    with pytest.raises(ConfigError, match="jitter: unknown key.*valid keys: flip_x_p"):
        load_run_config("deltaflow-cpu-small", ["data.augment.jitter=0.1"])
    with pytest.raises(ConfigError, match=r"model \(deltaflow\) configuration:\n  voxel: unknown key"):
        load_run_config("deltaflow-cpu-small", ["model.voxel=0.1"])
    with pytest.raises(ConfigError, match="model.name must be one of"):
        load_run_config("deltaflow-cpu-small", ["model.name=deltaflw"])
    with pytest.raises(ConfigError, match="checkpoint_every_minutes: Input should be greater than 0"):
        load_run_config("deltaflow-cpu-small", ["train.checkpoint_every_minutes=0"])
    assert load_run_config("deltaflow-cpu-small", ["train.checkpoint_every_minutes=null"]).train \
        .checkpoint_every_minutes is None
    with pytest.raises(ConfigError, match="unknown section"):
        RunConfig.from_dict({"model": {"name": "deltaflow"}, "optim": {}})
    with pytest.raises(ValueError, match="registered model config"):
        RunConfig(model=AugmentConfig())


def test_every_train_option_explains_itself():
    import argparse

    from deltaflow.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    actions = [a for a in sub.choices["train"]._actions if not isinstance(a, argparse._HelpAction)]
    assert {a.dest for a in actions} >= {"preset", "data", "resume", "init", "print_config", "debug", "overrides"}
    assert all(a.help and a.help.strip() for a in actions), [a.dest for a in actions if not a.help]
