"""``deltaflow.load``: a ready-to-predict model from bundled weights, a weights file, a checkpoint or a preset.

Weights are explicit, as in torchvision: a bundled name (``deltaflow-sim``), a ``.safetensors`` weights
file or a checkpoint path gives its trained weights (``model.weights`` says where they came from, how
they were trained and which reference quirks are in force); a preset name builds a random
initialisation (``model.weights is None``) and says so in one log line.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from deltaflow.config import ConfigError, list_presets, load_preset_dict
from deltaflow.models.checkpoint import (
    Weights,
    config_with_overrides,
    load_state_strict,
    read_checkpoint,
    split_checkpoint,
)
from deltaflow.models.bundled import BUNDLED, PRETRAIN_HINT, bundled_path
from deltaflow.models.reference import ego_note
from deltaflow.models.weights_file import SUFFIX, read_weights
from deltaflow.models.registry import build_config, build_model

log = logging.getLogger("deltaflow")


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``device`` as a torch device that exists here, or a ValueError naming the devices that do."""
    if device is None:
        return default_device()
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device {device!r} is not a device name ({err}); devices here: "
                         f"{', '.join(available_devices())}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {str(device)!r}: this PyTorch has no usable CUDA device; devices here: "
                             f"{', '.join(available_devices())}")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {str(device)!r}: only {torch.cuda.device_count()} CUDA device(s); devices "
                             f"here: {', '.join(available_devices())}")
    elif dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"device {str(device)!r} is not available; devices here: {', '.join(available_devices())}")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device {str(device)!r} is not supported; devices here: {', '.join(available_devices())}")
    return dev


def available_devices() -> list[str]:
    out = ["cpu"]
    if torch.cuda.is_available():
        out += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        out.append("mps")
    return out


def load(source: str | Path, device: str | torch.device | None = None, **overrides):
    """Model in eval mode on ``device`` (CUDA when present, else CPU).

    ``source``: the name of weights bundled with deltaflow (``deltaflow-sim``), a weights file
    (``.safetensors``, no pickled code), a checkpoint file (reference Lightning ``.ckpt``, deltaflow's
    trainer's ``.ckpt`` or deltaflow's own format: pickles, load only files you trust) or a preset name
    (random initialisation). ``overrides`` replace model
    config fields, e.g. ``num_frames=10`` or ``ego_precision="reference"``; they are validated like the
    config itself.
    """
    dev = resolve_device(device)
    path = Path(source)
    if str(source) in BUNDLED or path.suffix == SUFFIX:
        if str(source) in BUNDLED:
            path, kind = bundled_path(str(source)), "bundled"
            if not path.is_file():
                raise ConfigError(f"{source!r}: its bundled weights are not in this build ({path} is missing); "
                                  f"they are made by {PRETRAIN_HINT}")
        else:
            kind = "deltaflow-weights"
        contents = read_weights(path)
        config = build_config(config_with_overrides(contents.config, overrides))
        model = build_model(config)
        load_state_strict(model, contents.state, path)
        model.weights = Weights(path, kind, None, None, (), contents.provenance)
        log.info("%s", model.weights.report())
    elif path.suffix in (".ckpt", ".pt", ".pth") or path.is_file():
        contents = split_checkpoint(read_checkpoint(path), path)
        config = build_config(config_with_overrides(contents.config, overrides))
        model = build_model(config)
        load_state_strict(model, contents.state, path)
        quirks = list(contents.quirks)
        if contents.format == "reference" and hasattr(config, "ego_precision"):
            quirks.append(ego_note(config.ego_precision))
        model.weights = Weights(path, contents.format, contents.reference_model, contents.epoch, tuple(quirks))
        log.info("%s", model.weights.report())
    else:
        if str(source) not in list_presets():
            raise ConfigError(f"{source!r} is neither bundled weights, a weights or checkpoint file nor a preset; "
                              f"bundled: {', '.join(BUNDLED)}; presets: {', '.join(list_presets())}")
        preset = load_preset_dict(str(source))
        if "model" not in preset:
            raise ConfigError(f"preset {source!r} has no model section")
        config = build_config(config_with_overrides(preset["model"], overrides))
        model = build_model(config)
        model.weights = None
        if any(True for _ in model.parameters()):
            log.warning("%s: random initialisation (model.weights is None); pass a checkpoint path for trained "
                        "weights", source)
    return model.to(dev).eval()


@dataclass(frozen=True)
class ModelSpec:
    """A model to load when it is needed: ``load(source, device=device, **overrides)``.

    What ``deltaflow.metrics.evaluate_logs`` and ``write_submission`` take instead of a loaded model, so
    that their input checks run (and a finished run resumes) before any model is loaded; ``overrides``
    (e.g. ``ego_precision="reference"``) are validated by the model config, like ``load``'s."""

    source: str | Path
    device: str | torch.device | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    # Called with the loaded model (a command prints where its weights came from).
    on_load: Callable[[Any], None] | None = field(default=None, compare=False, repr=False)

    def load(self):
        model = load(self.source, device=self.device, **self.overrides)
        if self.on_load is not None:
            self.on_load(model)
        return model

    def __str__(self) -> str:
        return str(self.source)
