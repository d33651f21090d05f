"""Scene-flow losses on the residual flow: supervised (SPEC §3: DeFlow, ΔFlow, FastFlow3D, ZeroFlow;
supervised.py) and self-supervised (SPEC §8: SeFlow, TeFlow; selfsupervised.py), built by ``build_loss``
(build.py) from the ``train.loss`` config; both return a ``LossOutput`` (output.py)."""
from deltaflow.losses.build import build_loss
from deltaflow.losses.config import LossConfig
from deltaflow.losses.output import LossOutput
from deltaflow.losses.supervised import SceneFlowLoss

__all__ = ["LossConfig", "LossOutput", "SceneFlowLoss", "build_loss"]
