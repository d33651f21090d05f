"""Validated ``model:``, ``data:`` and ``train:`` sections of a preset, and the whole run configuration.

A preset YAML has three sections: ``model`` (the config class the model registry holds for
``model.name``), ``data`` (with its typed ``augment`` section) and ``train``. Each section is validated
once, by :func:`build_run_config`, into typed objects; unknown keys anywhere are errors naming the
valid keys. ``RunConfig.to_dict()`` is the plain dict checkpoints keep (``hyper_parameters["config"]``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SerializeAsAny, field_validator, model_validator

from deltaflow.config import ConfigError, StrictModel, deep_update, load_preset_dict, parse_overrides, validate
from deltaflow.data.augment import AugmentConfig
from deltaflow.losses.config import LossConfig

SECTIONS = ("model", "data", "train")


class DataConfig(StrictModel):
    """Where the preprocessed HDF5 logs are and how they are batched (per device)."""

    train: str = Field("train", description="folder of training .h5 logs, relative to --data (or absolute)")
    val: str | None = Field("val", description="folder of validation .h5 logs; null = no validation")
    train_index: Literal["flow", "all", "ssl"] = Field(
        "flow", description="SceneFlowDataset index: flow = frames with ground-truth flow; ssl = frames with "
        "self-supervision labels (`deltaflow label`), read without any ground-truth flow (SeFlow/TeFlow losses)")
    val_index: Literal["flow", "eval"] = Field("eval", description="eval: official eval frames (else every 5th)")
    batch_size: int = Field(2, ge=1, description="samples per device and step (global = × devices × nodes)")
    val_batch_size: int = Field(1, ge=1)
    num_workers: int = Field(2, ge=0)
    augment: AugmentConfig | None = Field(None, description="training augmentation; null = none")


class TrainConfig(StrictModel):
    """Optimiser, schedule, devices and checkpointing (SPEC §4). Defaults = the AV2 leaderboard recipe."""

    loss: LossConfig = LossConfig()
    optimizer: Literal["adam", "adamw"] = "adam"
    lr: float = Field(2e-3, gt=0, description="peak learning rate (after warm-up); the constant lr otherwise")
    min_lr: float = Field(2e-4, ge=0, description="cosine end value")
    weight_decay: float = Field(0.0, ge=0)
    lr_schedule: Literal["cosine", "constant", "step"] = "cosine"
    lr_step_epochs: float = Field(
        9.0, gt=0, description="step schedule: the lr is multiplied by lr_step_gamma every this many epochs")
    lr_step_gamma: float = Field(0.5, gt=0, le=1, description="step schedule: the factor")
    warmup_epochs: float = Field(2.0, ge=0, description="linear warm-up length (cosine schedule only)")
    max_epochs: int = Field(21, ge=1)
    max_steps: int = Field(-1, description="> 0: stop after this many optimiser steps (the schedule spans them)")
    gradient_clip: float | None = Field(5.0, gt=0, description="max gradient L2 norm; null = no clipping")
    ema_decay: float | None = Field(None, gt=0, lt=1, description=(
        "keep an exponential moving average of the weights (and batch-norm statistics) with this decay per step "
        "(Lightning's EMAWeightAveraging); validation and every checkpoint use the average; null = off"))
    freeze_batchnorm: bool = Field(False, description=(
        "keep every batch-norm layer's running statistics as they start (the layers stay in eval mode; their "
        "scale and shift still train): fine-tuning from trained weights on a few logs"))
    accumulate_grad_batches: int = Field(1, ge=1)
    seed: int = 42
    accelerator: Literal["auto", "cpu", "gpu", "cuda"] = "auto"
    devices: int | Literal["auto"] = Field("auto", description="per node; > 1 launches DDP")
    num_nodes: int = Field(1, ge=1)
    precision: Literal["32-true", "16-mixed", "bf16-mixed"] = "32-true"
    sync_batchnorm: bool = Field(True, description="SyncBatchNorm under multi-GPU DDP (torch has no CPU version)")
    save_top_k: int = Field(3, ge=-1, description="best checkpoints kept by val Mean Dynamic normalized EPE")
    checkpoint_every_minutes: float | None = Field(
        10.0, gt=0, description="refresh the resumable last.ckpt at least this often (a kill loses at most "
        "this much training); null = only at epoch ends and checkpoint_every_n_steps"
    )
    checkpoint_every_n_steps: int | None = Field(
        None, ge=1, description="also refresh last.ckpt every N optimiser steps"
    )
    val_every_n_epochs: int = Field(1, ge=1)
    limit_val_batches: int | float = Field(1.0, description="fraction or number of val batches per validation")
    log_every_n_steps: int = Field(10, ge=1)
    output_dir: str = "runs"
    run_name: str | None = Field(None, description="default: the preset name")
    progress_bar: bool = Field(True, description="a bar of the steps on a terminal (log lines elsewhere); false: "
                               "log lines only")
    progress_every_n_steps: int = Field(50, ge=1, description="steps between progress log lines")
    deterministic: bool = False

    @model_validator(mode="after")
    def _check(self):
        if self.lr_schedule == "cosine" and self.min_lr > self.lr:
            raise ValueError(f"min_lr ({self.min_lr}) must not exceed lr ({self.lr}) for the cosine schedule")
        if self.max_steps == 0 or self.max_steps < -1:
            raise ValueError(f"max_steps must be -1 (use max_epochs) or > 0, got {self.max_steps}")
        return self


class RunConfig(StrictModel):
    """A whole preset, each section a validated object; ``model`` is the config of the registered model."""

    model: SerializeAsAny[StrictModel]
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    preset: str | None = None

    @field_validator("model", mode="before")
    @classmethod
    def _model_config(cls, v):
        # A dict (a checkpoint's hyper-parameters) goes through the registry; an object must be the
        # config class registered under its name, so every RunConfig holds a model it can build.
        from deltaflow.models.registry import build_config, config_class

        if isinstance(v, dict):
            return build_config(v)
        if config_class(getattr(v, "name", None)) is not type(v):
            raise ValueError(f"model must be a mapping or a registered model config, got {type(v).__name__}")
        return v

    def model_config_obj(self):
        """The typed model config: ``self.model`` (kept for callers written when the section was a dict)."""
        return self.model

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every section, with the model's resolved defaults (what checkpoints keep)."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, sections: dict[str, Any]) -> "RunConfig":
        """A RunConfig from :meth:`to_dict`'s shape (a checkpoint's ``hyper_parameters["config"]``)."""
        return build_run_config(sections, preset=sections.get("preset"))


def load_run_config(preset: str | Path, overrides: list[str] | None = None) -> RunConfig:
    """Preset (name or YAML path) + dotted overrides (``train.lr=1e-3``) → validated :class:`RunConfig`."""
    raw = load_preset_dict(preset)
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"preset {preset}: unknown section(s) {unknown}; valid sections: {list(SECTIONS)}")
    if "model" not in raw:
        raise ConfigError(f"preset {preset}: missing the model section")
    merged = deep_update(raw, parse_overrides(overrides or []))
    unknown = sorted(set(merged) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"override of unknown section(s) {unknown}; valid sections: {list(SECTIONS)}")
    return build_run_config(merged, preset=Path(str(preset)).stem)


def build_run_config(sections: dict[str, Any], preset: str | None = None) -> RunConfig:
    """Validate each section once with its own class, so an error lists the keys valid where it occurred."""
    from deltaflow.models.registry import build_config

    unknown = sorted(set(sections) - set(SECTIONS) - {"preset"})
    if unknown:
        raise ConfigError(f"unknown section(s) {unknown}; valid sections: {list(SECTIONS)}")
    model = sections.get("model")
    if not isinstance(model, dict):
        raise ConfigError("the model section must be a mapping with at least `name`")
    model = build_config(model)
    data = dict(sections.get("data") or {})
    if data.get("augment") is not None:
        data["augment"] = validate(AugmentConfig, data["augment"], "data.augment")
    data = validate(DataConfig, data, "data")
    train = dict(sections.get("train") or {})
    train["loss"] = validate(LossConfig, train.get("loss") or {}, "train.loss")
    train = validate(TrainConfig, train, "train")
    ssl_loss, ssl_data = train.loss.is_self_supervised, data.train_index == "ssl"
    if ssl_loss != ssl_data:
        raise ConfigError(
            f"train.loss.name={train.loss.name} with data.train_index={data.train_index}: the self-supervised "
            f"losses (seflow, seflowpp, teflow) train on data.train_index=ssl (frames labelled by `deltaflow label`) and "
            f"the others on ground truth (flow); set both (e.g. a deltaflow-seflow-* / deltaflow-teflow-* preset)")
    if train.loss.name == "seflowpp" and model.num_frames < 3:
        raise ConfigError(f"train.loss.name=seflowpp checks each motion backwards against P_t−2: the model needs "
                          f"num_frames ≥ 3, got {model.num_frames} (the seflowpp-local preset: deflowpp, 3 frames)")
    return RunConfig(model=model, data=data, train=train, preset=preset)
