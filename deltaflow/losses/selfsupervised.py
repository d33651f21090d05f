"""Self-supervised losses as one callable: ``loss(pred, batch) → LossOutput`` (SeFlow, SeFlow++, TeFlow).

They read the batch's frames and their self-supervision labels (``Frames.dynamic`` / ``cluster``,
from ``deltaflow label``), never ground-truth flow. Everything is compared in the ego frame of P_t,
where the model works: a point p of P_{t−1} sits at q = p + F_ego (its static position at t), the
network's residual ΔF moves it to q + ΔF, and a frame at time offset k (in frames, from P_{t−1}) is
moved there with inv(pose_t)·pose_{t−1+k} in float64. Only the points the network saw (non-ground,
in range) are supervised; the target frames use their non-ground points inside the model's range.
History frames clamped at the start of a log (repeated timestamps) are left out. Terms are per
sample, then averaged over the batch.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch

from deltaflow.data.batch import FlowPrediction, SceneFlowBatch
from deltaflow.losses.chamfer import CloudIndex
from deltaflow.losses.config import LossConfig
from deltaflow.losses.output import LossOutput


@dataclass
class TargetFrame:
    points: torch.Tensor        # (M, 3) non-ground, in range, in the ego frame of P_t
    dynamic: torch.Tensor       # (M,) bool
    offset: float               # time from P_{t−1} in frames (P_t: +1, P_{t−2}: −1, …)

    @cached_property
    def index(self) -> CloudIndex:
        """KD-tree over all points, built on first use and shared by every term of the step."""
        return CloudIndex(self.points)

    @cached_property
    def dynamic_index(self) -> CloudIndex:
        return CloudIndex(self.points[self.dynamic])


@dataclass
class SelfSupervisedSample:
    """What the self-supervised terms see of one sample."""

    source: torch.Tensor        # (K, 3) q = static position at t of the supervised P_{t−1} points (no grad)
    residual: torch.Tensor      # (K, 3) predicted ΔF of those points (with grad)
    dynamic: torch.Tensor       # (K,) bool
    cluster: torch.Tensor       # (K,) int64, 0 = none
    next: TargetFrame           # P_t
    history: list[TargetFrame]  # P_{t−2}, P_{t−3}, … that are distinct frames (not clamped repeats); [] unless asked


def _in_range(points: torch.Tensor, point_cloud_range) -> torch.Tensor:
    if point_cloud_range is None:
        return torch.ones(len(points), dtype=torch.bool, device=points.device)
    lo = torch.as_tensor(point_cloud_range[:3], dtype=points.dtype, device=points.device)
    hi = torch.as_tensor(point_cloud_range[3:], dtype=points.dtype, device=points.device)
    return ((points >= lo) & (points < hi)).all(dim=1)


def split_samples(pred: FlowPrediction, batch: SceneFlowBatch, point_cloud_range=None,
                  history: bool = True) -> list[SelfSupervisedSample]:
    """The samples of a batch as the loss terms see them. ``history=False`` (SeFlow: P_t is its only
    target) leaves the history frames out rather than moving and cropping three unused clouds a sample."""
    f = batch.frames
    if f.dynamic is None or f.cluster is None:
        raise ValueError(f"batch of logs {batch.log_ids} has no self-supervision labels: self-supervised losses "
                         f"need data.train_index=ssl and logs labelled by `deltaflow label`")
    F = f.num_frames
    src_off = f.offsets[F - 2]
    ts = batch.timestamps.to(torch.float64)
    out = []
    for b in range(f.batch_size):
        s = slice(int(src_off[b]), int(src_off[b + 1]))
        keep = pred.in_range[s]
        p = f.points[F - 2][s][keep]
        source = (p.to(torch.float64) + pred.flow_ego[s][keep].to(torch.float64)).to(p.dtype).detach()
        inv_t = torch.linalg.inv(f.poses[b, F - 1])
        dt = float(ts[b, F - 1] - ts[b, F - 2])

        def frame(j: int) -> TargetFrame:
            o = f.offsets[j]
            sl = slice(int(o[b]), int(o[b + 1]))
            T = inv_t @ f.poses[b, j]
            pts, dyn = f.points[j][sl], f.dynamic[j][sl]
            if f.ground_mask is not None:
                pts, dyn = pts[~f.ground_mask[j][sl]], dyn[~f.ground_mask[j][sl]]
            pts = (pts.to(torch.float64) @ T[:3, :3].T + T[:3, 3]).to(p.dtype)
            m = _in_range(pts, point_cloud_range)
            offset = float(ts[b, j] - ts[b, F - 2]) / dt if dt > 0 else float(j - (F - 2))
            return TargetFrame(points=pts[m], dynamic=dyn[m], offset=offset)

        past, seen = [], {int(batch.timestamps[b, F - 2])}
        for j in (range(F - 3, -1, -1) if history else ()):
            t_j = int(batch.timestamps[b, j])
            if t_j in seen:
                continue  # a clamped repeat of a later frame: no information about the past
            seen.add(t_j)
            past.append(frame(j))
        out.append(SelfSupervisedSample(
            source=source, residual=pred.flow_residual[s][keep], dynamic=f.dynamic[F - 2][s][keep],
            cluster=f.cluster[F - 2][s][keep], next=frame(F - 1), history=past,
        ))
    return out


class SelfSupervisedLoss:
    """SeFlow, SeFlow++ or TeFlow (``config.name``), weights from ``config.self_supervised``."""

    self_supervised = True

    def __init__(self, config: LossConfig, point_cloud_range=None):
        if not config.is_self_supervised:
            raise ValueError(f"SelfSupervisedLoss needs train.loss.name seflow, seflowpp or teflow, got {config.name!r}")
        self.config = config
        self.point_cloud_range = None if point_cloud_range is None else [float(x) for x in point_cloud_range]

    def per_sample_terms(self, pred: FlowPrediction, batch: SceneFlowBatch) -> tuple[dict[str, torch.Tensor], int]:
        from deltaflow.losses.seflow import seflow_terms
        from deltaflow.losses.seflowpp import seflowpp_terms
        from deltaflow.losses.teflow import teflow_terms

        name = self.config.name
        fn = {"seflow": seflow_terms, "seflowpp": seflowpp_terms, "teflow": teflow_terms}[name]
        # P_t is SeFlow's only target: it needs no history frames moved and cropped
        samples = split_samples(pred, batch, self.point_cloud_range, history=name != "seflow")
        rows = [fn(s, self.config.self_supervised) for s in samples]
        terms = {k: torch.stack([r[k] for r in rows]) for k in rows[0]}
        return terms, sum(len(s.source) for s in samples)

    def __call__(self, pred: FlowPrediction, batch: SceneFlowBatch) -> LossOutput:
        per_sample, n = self.per_sample_terms(pred, batch)
        reduced = {k: v.mean() for k, v in per_sample.items()}
        total = torch.stack(list(reduced.values())).sum()
        return LossOutput(total=total, terms={k: v.detach() for k, v in reduced.items()}, num_points=n)
