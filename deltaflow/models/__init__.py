"""Scene-flow models (ΔFlow and its baselines), their configs, checkpoints and the ``load`` entry point."""
from deltaflow.models.api import available_devices, load
from deltaflow.models.checkpoint import CheckpointError, Weights, save_checkpoint
from deltaflow.models.registry import build_config, build_model, model_names

__all__ = ["CheckpointError", "Weights", "available_devices", "build_config", "build_model", "load", "model_names",
           "save_checkpoint"]
