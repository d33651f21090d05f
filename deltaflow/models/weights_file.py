"""Weights as data: a model's tensors and its provenance in one safetensors file, never pickled code.

A checkpoint (``.ckpt``, ``.pt``) is a pickle: loading it can run code, so only trusted files may be
loaded. The weights that ship with deltaflow, and those a user exports to share, are safetensors
files instead: a JSON header (the model config and where the weights came from) and raw tensors.

The header's metadata (all strings, as safetensors requires):

* ``format``: ``deltaflow-weights/1``;
* ``model_config``: the model config (JSON), from which the model is rebuilt;
* ``provenance``: JSON: ``name``, ``recipe`` (the command that trained it, steps, wall time, host),
  ``data`` (what it was trained on), and whatever else the exporter records.

A truncated or corrupt file, or a safetensors file of anything else, is one clear error naming it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from deltaflow.atomic_write import atomic_path

FORMAT = "deltaflow-weights/1"
SUFFIX = ".safetensors"


class WeightsFileError(ValueError):
    """A weights file that cannot be read as deltaflow weights; the message names the file."""


@dataclass
class WeightsFile:
    config: dict[str, Any]            # the model config
    state: dict[str, torch.Tensor]
    provenance: dict[str, Any]


def save_weights(model: torch.nn.Module, path: str | Path, provenance: dict[str, Any]) -> Path:
    """Write ``model``'s config and state (tensors as they are, on the CPU) to ``path`` atomically."""
    from safetensors.torch import save_file

    path = Path(path)
    if path.suffix != SUFFIX:
        raise ValueError(f"{path}: a weights file ends in {SUFFIX}")
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT, "model_config": json.dumps(model.config.model_dump(mode="json"), sort_keys=True),
                "provenance": json.dumps(provenance)}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=metadata)
    return path


def read_weights(path: str | Path) -> WeightsFile:
    """The config, tensors and provenance of a deltaflow weights file (tensors on the CPU)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as err:
        raise WeightsFileError(f"{path}: not a readable safetensors file (truncated or corrupt?): {err}") from None
    if meta.get("format") != FORMAT:
        raise WeightsFileError(f"{path}: a safetensors file but not deltaflow weights (format "
                               f"{meta.get('format')!r}, expected {FORMAT!r})")
    try:
        config = json.loads(meta["model_config"])
        provenance = json.loads(meta.get("provenance", "{}"))
    except (KeyError, json.JSONDecodeError) as err:
        raise WeightsFileError(f"{path}: its header's model_config or provenance is not valid JSON ({err})") from None
    if not isinstance(config, dict) or "name" not in config:
        raise WeightsFileError(f"{path}: its model_config names no model")
    return WeightsFile(config, state, provenance if isinstance(provenance, dict) else {})
