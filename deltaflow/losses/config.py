"""Validated loss configuration (the ``train.loss`` section of a preset)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from deltaflow.config import StrictModel

LossName = Literal["deltaflow", "deflow", "fastflow3d", "zeroflow", "seflow", "teflow"]
SELF_SUPERVISED_LOSSES = ("seflow", "teflow")


class SelfSupervisedLossConfig(StrictModel):
    """Weights and settings of the SeFlow / TeFlow losses (deltaflow/losses/seflow.py, teflow.py).

    Where the values come from: the four SeFlow weights (all 1.0) and the 2 m Chamfer cap are the
    SeFlow reference's training command and loss; squared Chamfer distances are what its Chamfer
    kernel returns. The TeFlow values (history weight, top-k, RANSAC inlier radius, candidate cap) are
    our choices where the sources at hand give none (SPEC §8 names the terms only)."""

    chamfer_weight: float = Field(1.0, ge=0, description="Chamfer P_{t−1}+F ↔ P_t (both ways, capped)")
    dynamic_chamfer_weight: float = Field(1.0, ge=0, description="SeFlow: Chamfer of the dynamic points only")
    static_weight: float = Field(1.0, ge=0, description="mean ‖ΔF‖ of the points labelled static")
    cluster_weight: float = Field(1.0, ge=0, description="SeFlow: each cluster follows its largest NN motion")
    temporal_cluster_weight: float = Field(1.0, ge=0, description="TeFlow: clusters follow their consensus motion")
    history_chamfer_weight: float = Field(
        0.5, ge=0, description="TeFlow: weight of the mean backward Chamfer P_{t−1}−kF ↔ P_{t−1−k} over history frames")
    chamfer_cap_m: float | None = Field(2.0, gt=0, description="pairs farther apart are left out; null = no cap")
    dynamic_chamfer_cap_m: float | None = Field(None, gt=0, description="cap of the dynamic Chamfer (reference: none)")
    chamfer_squared: bool = Field(True, description="squared distances in the Chamfer terms")
    top_k: int = Field(5, ge=1, description="TeFlow: motion candidates with the most RANSAC inliers averaged")
    ransac_inlier_m: float = Field(
        0.25, gt=0, description="TeFlow: a cluster point moved by a candidate agrees when a dynamic point of that "
        "frame is this close (metres)")
    max_candidates: int = Field(256, ge=8, description="TeFlow: candidates per cluster and frame (subsampled)")


class LossConfig(StrictModel):
    name: LossName = Field(
        "deltaflow", description="deltaflow = DeFlow + category-balanced + instance (SPEC §3); seflow / teflow = "
        "self-supervised (no ground truth; needs data.train_index=ssl and `deltaflow label`)")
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
