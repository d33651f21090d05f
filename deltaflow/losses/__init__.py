"""Scene-flow losses on the residual flow: supervised (SPEC §3: DeFlow, ΔFlow, FastFlow3D, ZeroFlow) and
self-supervised (SPEC §8: SeFlow, TeFlow; deltaflow/losses/selfsupervised.py)."""
from deltaflow.losses.config import LossConfig
from deltaflow.losses.deltaflow_loss import LossOutput, SceneFlowLoss, build_loss

__all__ = ["LossConfig", "LossOutput", "SceneFlowLoss", "build_loss"]
