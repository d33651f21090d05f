"""Weights that ship inside the package: ``deltaflow.load("deltaflow-sim")``.

Trained only on simulated logs (several rigs, domain randomisation) by ``benchmarks/pretrain.py``, whose
exact command, steps and wall time each file records in its header (``model.weights.report()``). The
files are safetensors (:mod:`deltaflow.models.weights_file`): loading them runs no pickled code.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from deltaflow.models.weights_file import SUFFIX

# name → what it is (the file is deltaflow/weights/<name>.safetensors)
BUNDLED = {
    "deltaflow-sim": "ΔFlow, 5 frames, the deltaflow-cpu-small network, trained on simulated logs of five rigs",
}
PRETRAIN_HINT = "python benchmarks/pretrain.py (see the README's 'Bundled weights')"


def weights_dir() -> Path:
    return Path(str(resources.files("deltaflow") / "weights"))


def bundled_path(name: str) -> Path:
    return weights_dir() / f"{name}{SUFFIX}"


def available_bundled() -> list[str]:
    """The bundled names whose file is in this build."""
    return [n for n in BUNDLED if bundled_path(n).is_file()]
