"""Neural Scene Flow Prior (Li et al., NeurIPS 2021), as run by the OpenSceneFlow reference.

No training: for every sample, P_t−1 is moved into the ego frame of P_t, and a fresh MLP
prior f (3 → 128 ×8 → 3, ReLU) plus a backward MLP g are fitted to that one pair by Adam (lr 8e-3,
≤ 5000 iterations, early stop when the loss has not dropped by ``min_delta`` for 30 iterations):

    loss = C(p + f(p), q) + C(p + f(p) − g(p + f(p)), p),   p ∈ P_t−1, q ∈ P_t

with C the truncated Chamfer distance of the reference: squared nearest-neighbour distances, those
≥ 2 m² set to 0, mean over each direction, summed. f is the residual flow (ego motion removed); the
weights of the lowest loss are kept. Nearest neighbours come from the losses' KD-tree
(``deltaflow.losses.chamfer.CloudIndex``, CPU) or chunked ``torch.cdist`` (GPU); neither needs a CUDA
extension. With ``max_points`` the prior is fitted to a
random subset and then evaluated on every point (it is a continuous function of position).
Ground points and points outside ``point_cloud_range`` get ego flow only.
"""
from __future__ import annotations

import copy
import time
from typing import ClassVar, Literal

import numpy as np
import torch
from pydantic import Field
from torch import nn
from tqdm.auto import tqdm

from deltaflow.data.batch import FlowPrediction, Frames
from deltaflow.losses.chamfer import CloudIndex, nearest
from deltaflow.models.base import SceneFlowModel
from deltaflow.models.config import PointRangeConfig
from deltaflow.models.registry import register

CDIST_CHUNK_ELEMENTS = 1 << 24   # distance-matrix entries per cdist chunk (64 MiB in float32)


class PriorOptimisationConfig(PointRangeConfig):
    """What NSFP and FastNSF share: the MLP prior fitted per sample by Adam with early stopping (defaults =
    the references', SPEC §2)."""

    exact_num_frames: ClassVar[int | None] = 2
    filter_size: int = Field(128, ge=1, description="hidden width of the MLP prior")
    layer_size: int = Field(8, ge=1, description="hidden layers of the MLP prior")
    iterations: int = Field(5000, ge=1, description="most optimisation steps per sample")
    lr: float = Field(8e-3, gt=0, description="Adam learning rate")
    min_delta: float = Field(5e-5, ge=0, description="a loss drop below this does not count as progress")
    early_patience: int = Field(30, ge=0, description="stop after this many steps without progress; 0 = never")
    max_points: int | None = Field(None, ge=1, description="fit to at most this many random points per frame "
                                   "(the fitted prior still predicts every point); null = all points")
    nearest: Literal["auto", "kdtree", "cdist"] = Field(
        "auto", description="nearest neighbours: KD-tree (CloudIndex), chunked torch.cdist, or auto (cdist on CUDA)")
    seed: int = Field(0, description="seeds the prior's initialisation and the subsampling, per sample")
    progress: bool = Field(True, description="show a tqdm bar of the iterations of each sample")


class NSFPConfig(PriorOptimisationConfig):
    """Defaults = the reference's NSFP (SPEC §2)."""

    name: Literal["nsfp"] = "nsfp"
    truncate_dist: float = Field(2.0, gt=0, description="squared NN distances (m²) at or above this count as 0")


def neural_prior(filter_size: int = 128, layer_size: int = 8) -> nn.Sequential:
    """3 → filter_size (×layer_size hidden layers, ReLU) → 3."""
    layers: list[nn.Module] = [nn.Linear(3, filter_size), nn.ReLU()]
    for _ in range(layer_size - 1):
        layers += [nn.Linear(filter_size, filter_size), nn.ReLU()]
    layers.append(nn.Linear(filter_size, 3))
    return nn.Sequential(*layers)


def nearest_index(query: torch.Tensor, ref: torch.Tensor, method: Literal["kdtree", "cdist"],
                  tree=None) -> torch.Tensor:
    """Row of the nearest ``ref`` point of every ``query`` point (no gradient). ``tree``: a CloudIndex of ``ref``."""
    with torch.no_grad():
        if method == "kdtree":
            return nearest(query, tree if tree is not None else ref)
        step = max(1, CDIST_CHUNK_ELEMENTS // max(1, len(ref)))
        return torch.cat([torch.cdist(query[i:i + step], ref).argmin(dim=1) for i in range(0, len(query), step)])


def truncated_chamfer(x: torch.Tensor, y: torch.Tensor, truncate: float, method, y_tree=None) -> torch.Tensor:
    """Reference NSFP Chamfer: squared NN distances both ways, ≥ ``truncate`` set to 0, mean each way, summed.
    The assignment is found without gradient; the distances to it are differentiable."""
    dx = ((x - y[nearest_index(x, y, method, y_tree)]) ** 2).sum(dim=1)
    dy = ((y - x[nearest_index(y, x, method)]) ** 2).sum(dim=1)
    dx = torch.where(dx >= truncate, torch.zeros_like(dx), dx)
    dy = torch.where(dy >= truncate, torch.zeros_like(dy), dy)
    return dx.mean() + dy.mean()


class EarlyStopping:
    """Stop after ``patience`` steps without the loss dropping below best − ``min_delta`` (NaN stops)."""

    def __init__(self, patience: int, min_delta: float):
        self.patience, self.min_delta = patience, min_delta
        self.best: float | None = None
        self.bad_steps = 0

    def step(self, loss: float) -> bool:
        if self.patience == 0:
            return False
        if self.best is None:
            self.best = loss
            return False
        if not np.isfinite(loss):
            return True
        if loss < self.best - self.min_delta:
            self.best, self.bad_steps = loss, 0
        else:
            self.bad_steps += 1
        return self.bad_steps >= self.patience


class NSFP(SceneFlowModel):
    def __init__(self, config: NSFPConfig | None = None):
        super().__init__()
        self.config = config or NSFPConfig()
        # No learned weights; the buffer carries the device that `load(..., device=)` chose.
        self.register_buffer("_device_anchor", torch.zeros(0), persistent=False)
        self.last_report: list[dict] = []   # per sample of the last predict(); forward() leaves it alone

    def remember(self, out: FlowPrediction) -> None:
        super().remember(out)
        self.last_report = optimisation_report(out)

    def forward(self, frames: Frames) -> FlowPrediction:
        ego = self.ego_compensation(frames)
        moved = ego.points
        used = []
        for f in (0, 1):
            keep = self.config.in_range(moved[f]) & torch.isfinite(moved[f]).all(dim=1)
            if frames.ground_mask is not None:
                keep &= ~frames.ground_mask[f]
            used.append(keep)
        reports, rows, residuals = [], [], []
        off0, off1 = frames.offsets[0].tolist(), frames.offsets[1].tolist()
        for b in range(frames.batch_size):   # one optimisation per sample: the method itself
            rows0 = off0[b] + torch.nonzero(used[0][off0[b]:off0[b + 1]]).squeeze(1)
            p1 = moved[1][off1[b]:off1[b + 1]][used[1][off1[b]:off1[b + 1]]]
            if len(rows0) == 0 or len(p1) == 0:
                reports.append({"iterations": 0, "best_loss": float("nan"), "stopped_early": False,
                                "seconds": 0.0, "points": (len(rows0), len(p1))})
                continue
            flow, report = self.fit_and_predict(moved[0][rows0], p1, b)
            rows.append(rows0)
            residuals.append(flow)
            reports.append(report)
        extras = {"nsfp_iterations": torch.tensor([r["iterations"] for r in reports]),
                  "nsfp_loss": torch.tensor([r["best_loss"] for r in reports], dtype=torch.float64),
                  "nsfp_stopped_early": torch.tensor([r["stopped_early"] for r in reports], dtype=torch.bool),
                  "nsfp_seconds": torch.tensor([r["seconds"] for r in reports], dtype=torch.float64),
                  "nsfp_points": torch.tensor([r["points"] for r in reports], dtype=torch.int64).view(-1, 2)}
        if not rows:
            return ego.prediction(None, None, 0, extras)
        return ego.prediction(torch.cat(rows), torch.cat(residuals), 0, extras)

    def fit_and_predict(self, p0: torch.Tensor, p1: torch.Tensor, sample: int) -> tuple[torch.Tensor, dict]:
        """Fit the prior to (p0 → p1), both in the ego frame of P_t: its residual flow at every p0 point and
        the optimisation's report (iterations, best loss, early stop, seconds, points fitted)."""
        c = self.config
        method = c.nearest if c.nearest != "auto" else ("cdist" if p0.is_cuda else "kdtree")
        start = time.perf_counter()
        # Gradients even under predict()'s no_grad or Lightning's inference_mode; inputs are cloned
        # so that no inference-mode tensor is saved for backward.
        with torch.inference_mode(False), torch.enable_grad():
            p0, p1 = p0.detach().clone(), p1.detach().clone()
            with torch.random.fork_rng(devices=[]):   # seeded per sample, global RNG untouched
                torch.manual_seed(c.seed)
                fit0 = p0[torch.randperm(len(p0))[:c.max_points].to(p0.device)] if c.max_points else p0
                fit1 = p1[torch.randperm(len(p1))[:c.max_points].to(p1.device)] if c.max_points else p1
                net = neural_prior(c.filter_size, c.layer_size).to(p0.device)
                net_inv = copy.deepcopy(net)   # the reference starts the backward prior as a copy
            objective, params = self.objective(fit0, fit1, net, net_inv, method)
            optimizer = torch.optim.Adam(params, lr=c.lr, weight_decay=0)
            stopper = EarlyStopping(c.early_patience, c.min_delta)
            best_loss, best_state, it, stopped = float("inf"), copy.deepcopy(net.state_dict()), 0, False
            bar = tqdm(total=c.iterations, desc=f"{type(self).__name__} sample {sample}", leave=False,
                       disable=not c.progress)
            for it in range(1, c.iterations + 1):
                optimizer.zero_grad(set_to_none=True)
                loss = objective()
                value = float(loss.detach())
                if value <= best_loss:   # the weights that gave this loss (before this step)
                    best_loss, best_state = value, copy.deepcopy(net.state_dict())
                if stopper.step(value):
                    stopped = True
                    break
                loss.backward()
                optimizer.step()
                bar.update(1)
                if it % 25 == 0:
                    bar.set_postfix(loss=f"{value:.5f}")
            bar.close()
            net.load_state_dict(best_state)
            with torch.no_grad():
                flow = net(p0)
        return flow.detach(), {"iterations": it, "best_loss": best_loss, "stopped_early": stopped,
                               "seconds": time.perf_counter() - start, "points": (len(fit0), len(fit1))}


    def objective(self, fit0, fit1, net, net_inv, method):
        """(loss of the current weights as a callable, the parameters Adam moves): NSFP's truncated Chamfer of
        the warped points to P_t plus the cycle back through the inverse prior."""
        c = self.config
        trees = {}
        if method == "kdtree":   # the targets that do not move get their tree once
            trees = {"p1": CloudIndex(fit1.detach()), "p0": CloudIndex(fit0.detach())}

        def loss():
            warped = fit0 + net(fit0)
            return (truncated_chamfer(warped, fit1, c.truncate_dist, method, trees.get("p1"))
                    + truncated_chamfer(warped - net_inv(warped), fit0, c.truncate_dist, method, trees.get("p0")))
        return loss, [*net.parameters(), *net_inv.parameters()]


def optimisation_report(out: FlowPrediction) -> list[dict]:
    """Per sample of an NSFP prediction: iterations, best loss, early stop, seconds and points fitted."""
    e = out.extras
    return [{"sample": b, "iterations": int(e["nsfp_iterations"][b]), "best_loss": float(e["nsfp_loss"][b]),
             "stopped_early": bool(e["nsfp_stopped_early"][b]), "seconds": float(e["nsfp_seconds"][b]),
             "points": tuple(int(v) for v in e["nsfp_points"][b])} for b in range(len(e["nsfp_iterations"]))]


register(NSFPConfig, NSFP)
