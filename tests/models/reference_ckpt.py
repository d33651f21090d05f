"""Reference-style checkpoints for tests, made from the reference's own files in ../shared/fixtures: the
fixture's pickled ``hyper_parameters`` (an OmegaConf cfg as the reference trainer writes it), with some
``cfg.model.target`` entries replaced and the weights of another model."""
from __future__ import annotations

import copy

import torch
from omegaconf import OmegaConf

from tests.conftest import FIXTURES


def reference_style_checkpoint(fixture: str, model, path, target=None, state=None):
    """Save ``model``'s weights (or ``state``, a prefix-free state dict) with the cfg of ``fixture``'s
    reference checkpoint, its ``model.target`` updated by ``target`` (a value None deletes the key)."""
    raw = torch.load(FIXTURES / fixture / "reference.ckpt", map_location="cpu", weights_only=False)
    hp = copy.deepcopy(raw["hyper_parameters"])
    cfg = OmegaConf.to_container(hp["cfg"], resolve=True)
    for key, value in (target or {}).items():
        if value is None:
            cfg["model"]["target"].pop(key, None)
        else:
            cfg["model"]["target"][key] = value
    hp["cfg"] = OmegaConf.create(cfg)
    weights = model.state_dict() if state is None else state
    torch.save({**{k: v for k, v in raw.items() if k not in ("state_dict", "hyper_parameters")},
                "state_dict": {f"model.{k}": v for k, v in weights.items()}, "hyper_parameters": hp}, path)
    return path
