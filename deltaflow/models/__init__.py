"""Scene-flow models: what a model is and how it is built and loaded, the networks and their blocks.

    api.py         ``load`` (checkpoint path or preset → model in eval mode), ``ModelSpec``, devices
    base.py        ``SceneFlowModel``: forward(Frames) → FlowPrediction, numpy ``predict``
    config.py      ``ModelConfig`` (num_frames), ego compensation and voxel-grid configs
    registry.py    config ``name`` → (config, model); every module of networks/ registers itself
    checkpoint.py  reading checkpoint files, deltaflow's own format, strict loading of weights
    reference.py   reference (OpenSceneFlow) checkpoints: config translation, published configurations
    networks/      ΔFlow, Flow4D, DeFlow, FastFlow3D, NSFP, ego-motion flow
    blocks/        what the networks share: ego compensation, encoders, U-Nets, decoders, pillar model

Services that run a model over data are in ``deltaflow.inference`` (sequence.py, stream.py).
"""
from deltaflow.models.api import ModelSpec, available_devices, load
from deltaflow.models.checkpoint import CheckpointError, Weights, save_checkpoint
from deltaflow.models.registry import build_config, build_model, model_names

__all__ = ["CheckpointError", "ModelSpec", "Weights", "available_devices", "build_config", "build_model", "load",
           "model_names", "save_checkpoint"]
