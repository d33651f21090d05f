"""``build_loss``: the loss a ``train.loss`` config names, supervised or self-supervised."""
from __future__ import annotations

from deltaflow.config import validate
from deltaflow.losses.config import LossConfig
from deltaflow.losses.supervised import SceneFlowLoss


def build_loss(config: LossConfig | dict | None = None, point_cloud_range=None):
    """The loss of ``config``: a :class:`SceneFlowLoss` on labels, or for seflow / teflow a
    :class:`~deltaflow.losses.selfsupervised.SelfSupervisedLoss` on the batch (``point_cloud_range``:
    the model's, which bounds the target frames' points)."""
    if isinstance(config, dict):
        config = validate(LossConfig, config, "train.loss")
    if config is not None and config.is_self_supervised:
        from deltaflow.losses.selfsupervised import SelfSupervisedLoss

        return SelfSupervisedLoss(config, point_cloud_range)
    return SceneFlowLoss(config)
