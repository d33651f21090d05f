"""Checkpoints: reading any supported file, deltaflow's own format, and strict loading of weights.

Lightning files (the reference's and deltaflow's trainer's) hold ``state_dict`` with the prefix ``model.``;
the reference's keep the resolved training config in ``hyper_parameters.cfg`` (an OmegaConf object, so
unpickling needs omegaconf and ``weights_only=False``), which deltaflow/models/reference.py translates.
Checkpoints are pickles: load only files you trust. Loading is strict: any missing, unexpected or
mis-shaped key is reported by name and the load fails.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import deltaflow
from deltaflow.atomic_write import atomic_path
from deltaflow.config import ConfigError
from deltaflow.models.reference import model_config_from_reference

FORMAT_KEY = "deltaflow_checkpoint_version"
FORMAT_VERSION = 1
# Lightning checkpoints written by deltaflow's trainer keep the validated run config (all preset
# sections) under this hyper-parameter: the argument name of ``SceneFlowModule.__init__``.
LIGHTNING_CONFIG_KEY = "config"


class CheckpointError(ValueError):
    """A checkpoint whose weights do not fit the model; the message lists the offending keys."""


@dataclass(frozen=True)
class Weights:
    """Where a model's trained weights came from: ``model.weights`` (None for a preset's random init)."""

    path: Path
    format: str                      # "reference" (OpenSceneFlow Lightning), "deltaflow", "deltaflow-lightning"
    reference_model: str | None      # the reference's model name, for reference files
    epoch: int | None
    quirks: tuple[str, ...] = ()     # reference behaviours reproduced for these weights
    provenance: dict | None = None   # weights files: name, recipe, data (deltaflow.models.weights_file)

    def report(self) -> str:
        """Multi-line load report: the file, its format, its recipe and data, the reference quirks in force."""
        what = {"reference": f"OpenSceneFlow reference checkpoint ({self.reference_model})",
                "deltaflow": "deltaflow checkpoint",
                "deltaflow-lightning": "deltaflow training checkpoint",
                "deltaflow-weights": "deltaflow weights file",
                "bundled": "weights bundled with deltaflow"}.get(self.format, self.format)
        epoch = "" if self.epoch is None else f", epoch {self.epoch}"
        lines = [f"weights: {self.path} ({what}{epoch})"]
        for key in ("name", "recipe", "data"):
            value = (self.provenance or {}).get(key)
            if value:
                lines.append(f"  {key}: {value if isinstance(value, str) else _one_line(value)}")
        if self.quirks:
            lines.append("reference quirks in force:")
            lines += [f"  - {q}" for q in self.quirks]
        return "\n".join(lines)


def _one_line(value) -> str:
    if isinstance(value, dict):
        return ", ".join(f"{k} {_one_line(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return " ".join(_one_line(v) for v in value)
    return str(value)


@dataclass
class CheckpointContents:
    config: dict[str, Any]            # our model-config dict
    state: dict[str, torch.Tensor]    # model state dict without the Lightning prefix
    format: str
    reference_model: str | None = None
    epoch: int | None = None
    quirks: list[str] = field(default_factory=list)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        # Trusted input only: reference checkpoints pickle an OmegaConf config.
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({type(err).__name__}: {err})") from err


def _plain(obj: Any) -> Any:
    """OmegaConf containers → plain dicts/lists (without importing omegaconf when not needed)."""
    if type(obj).__module__.startswith("omegaconf"):
        from omegaconf import OmegaConf

        return OmegaConf.to_container(obj, resolve=True)
    return obj


def split_checkpoint(raw: dict[str, Any], path: Path) -> CheckpointContents:
    """Model config, weights and provenance of any supported checkpoint."""
    if FORMAT_KEY in raw:
        return CheckpointContents(dict(raw["model_config"]), raw["state_dict"], "deltaflow")
    if "state_dict" not in raw:
        raise CheckpointError(f"{path}: no 'state_dict' entry: not a Lightning or deltaflow checkpoint")
    hp = _plain(raw.get("hyper_parameters") or {})
    state = {k[len("model."):]: v for k, v in raw["state_dict"].items() if k.startswith("model.")}
    if not state:
        raise CheckpointError(f"{path}: state_dict has no 'model.'-prefixed keys")
    epoch = raw.get("epoch")
    epoch = int(epoch) if isinstance(epoch, int) else None
    ours = _plain(hp.get(LIGHTNING_CONFIG_KEY))
    if isinstance(ours, dict) and isinstance(ours.get("model"), dict):
        return CheckpointContents(dict(ours["model"]), state, "deltaflow-lightning", epoch=epoch)
    if "cfg" in hp:
        quirks: list[str] = []
        try:
            name, config = model_config_from_reference(_plain(hp["cfg"]), quirks)
        except ValueError as err:
            raise CheckpointError(f"{path}: {err}") from None
        return CheckpointContents(config, state, "reference", name, epoch, quirks)
    raise CheckpointError(f"{path}: hyper_parameters has neither 'cfg' (reference) nor "
                          f"'{LIGHTNING_CONFIG_KEY}' (deltaflow): cannot tell which model it holds")


def load_state_strict(model: torch.nn.Module, state: dict[str, torch.Tensor], path: Path) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shaped = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or shaped:
        def show(keys, fmt=str):
            more = f" … (+{len(keys) - 8} more)" if len(keys) > 8 else ""
            return ", ".join(fmt(k) for k in keys[:8]) + more

        lines = [f"{path}: checkpoint does not match the model built from its config"]
        if missing:
            lines.append(f"  missing ({len(missing)}): {show(missing)}")
        if unexpected:
            lines.append(f"  unexpected ({len(unexpected)}): {show(unexpected)}")
        if shaped:
            lines.append(f"  mis-shaped ({len(shaped)}): " + show(
                shaped, lambda k: f"{k} checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"))
        raise CheckpointError("\n".join(lines))
    model.load_state_dict(state, strict=True)


def save_checkpoint(model, path: str | Path) -> Path:
    """Write deltaflow's own format (validated config + weights), atomically."""
    path = Path(path)
    with atomic_path(path, writer_errors=(RuntimeError,)) as tmp:   # torch's zip writer: RuntimeError
        torch.save({
            FORMAT_KEY: FORMAT_VERSION,
            "deltaflow_version": deltaflow.__version__,
            "model_config": model.config.model_dump(mode="json"),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        }, tmp)
    return path


def config_with_overrides(config: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    merged = dict(config)
    for k, v in overrides.items():
        if k == "name":
            raise ConfigError("the model name cannot be overridden")
        merged[k] = v
    return merged
