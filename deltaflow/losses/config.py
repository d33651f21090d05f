"""Validated loss configuration (the ``train.loss`` section of a preset)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from deltaflow.config import StrictModel

LossName = Literal["deltaflow", "deflow", "fastflow3d", "zeroflow", "seflow", "seflowpp", "teflow"]
SELF_SUPERVISED_LOSSES = ("seflow", "seflowpp", "teflow")


class SelfSupervisedLossConfig(StrictModel):
    """Weights and settings of the SeFlow / TeFlow losses (deltaflow/losses/seflow.py, teflow.py).

    Where the values come from: the SeFlow and TeFlow references' losses and training commands —
    all four weights 1.0, the Chamfer cap 2 m (their squared cap 4; TeFlow's grows ×|k| with the frame
    offset k), squared distances (their Chamfer kernel's), the dynamic terms only above 256 dynamic
    points per cloud, history Chamfer weights ½^|k|, and TeFlow's cluster vote: top 5 candidates per
    frame, cosine threshold 0.7071, time decay 0.9, network estimate weight 1.0."""

    chamfer_weight: float = Field(1.0, ge=0, description="Chamfer P_{t−1}+F ↔ P_t (both ways, capped)")
    dynamic_chamfer_weight: float = Field(1.0, ge=0, description="Chamfer of the dynamic points only")
    static_weight: float = Field(1.0, ge=0, description="mean ‖ΔF‖ of the points labelled static")
    cluster_weight: float = Field(
        1.0, ge=0, description="SeFlow: each cluster follows its most displaced point; TeFlow: clusters follow "
        "their voted motion over the window")
    history_chamfer_decay: float = Field(
        0.5, ge=0, le=1, description="TeFlow: a history frame at offset k weighs this^|k| in the Chamfer terms")
    chamfer_cap_m: float | None = Field(
        2.0, gt=0, description="pairs farther apart are left out (TeFlow: ×√|k|); null = no cap")
    chamfer_squared: bool = Field(True, description="squared distances in the Chamfer terms")
    min_dynamic_points: int = Field(
        256, ge=0, description="the dynamic Chamfer (and SeFlow's cluster term) need more dynamic points than "
        "this in both clouds")
    top_k: int = Field(5, ge=1, description="TeFlow: candidates per frame, the cluster points farthest from it")
    ransac_cos_threshold: float = Field(
        0.7071, ge=-1, le=1, description="TeFlow: candidates agree when their cosine similarity exceeds this")
    time_decay: float = Field(0.9, gt=0, le=1, description="TeFlow: a candidate from offset k weighs this^|k|")
    network_estimate_weight: float = Field(
        1.0, ge=0, description="TeFlow: weight of the network's own mean cluster flow among the candidates")


class LossConfig(StrictModel):
    name: LossName = Field(
        "deltaflow", description="deltaflow = DeFlow + category-balanced + instance (SPEC §3); seflow / seflowpp / "
        "teflow = self-supervised (no ground truth; needs data.train_index=ssl and `deltaflow label`)")
    reference_variant: bool = Field(
        False,
        description="reproduce the reference: background weight 0.1, sum over the batch, exp kept in the graph "
        "and unclamped, instance id 0 treated as an instance, flow_is_valid ignored",
    )
    instance_exp_max: float | None = Field(
        3.0, gt=0, description="paper mode: clamp ê (m) inside the detached exp weight; null = no clamp"
    )
    self_supervised: SelfSupervisedLossConfig = SelfSupervisedLossConfig()

    @property
    def is_self_supervised(self) -> bool:
        return self.name in SELF_SUPERVISED_LOSSES
