"""Test doubles for the training tests: a tiny model that follows the model interface
(``forward(Frames) → FlowPrediction``, registered like every model) and small in-memory samples."""
from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.config import StrictModel
from deltaflow.data.batch import FlowLabelSample, FlowPrediction, Frames, FrameSample, SceneFlowSample
from deltaflow.models.registry import register


class TinyConfig(StrictModel):
    name: Literal["tiny_test"] = "tiny_test"
    num_frames: int = 2


class TinyFlow(nn.Module):
    """Per-point MLP with a BatchNorm (so DDP/BN paths are exercised) predicting the residual flow."""

    def __init__(self, config: TinyConfig):
        super().__init__()
        self.config = config
        self.net = nn.Sequential(nn.Linear(3, 16), nn.BatchNorm1d(16), nn.ReLU(), nn.Linear(16, 3))

    def forward(self, frames: Frames) -> FlowPrediction:
        p = frames.points[-2]
        b = frames.batch_index(frames.num_frames - 2)
        T = (torch.linalg.inv(frames.poses[:, -1]) @ frames.poses[:, -2])[b]
        p64 = p.to(torch.float64)
        ego = (torch.einsum("nij,nj->ni", T[:, :3, :3], p64) + T[:, :3, 3] - p64).float()
        residual = self.net(p / 20.0)
        return FlowPrediction(flow_total=ego + residual, flow_ego=ego, flow_residual=residual,
                              offsets=frames.offsets[-2], in_range=torch.ones(len(p), dtype=torch.bool),
                              num_delta_voxels=len(p))


register(TinyConfig, TinyFlow)

TINY_MODEL = {"name": "tiny_test", "num_frames": 2}


def make_sample(seed: int, n_static: int = 40, n_car: int = 24, n_parked: int = 8) -> SceneFlowSample:
    """Two frames; the ego drives 0.5 m/frame along x; a CAR moves 1 m/frame along y, another is parked."""
    rng = np.random.default_rng(seed)
    pts0 = rng.uniform([-20, -20, 0], [20, 20, 2], (n_static + n_car + n_parked, 3)).astype(np.float32)
    pose0 = np.eye(4)
    pose1 = np.eye(4)
    pose1[0, 3] = 0.5
    ego1_SE3_ego0 = np.linalg.inv(pose1) @ pose0
    flow = (pts0 @ ego1_SE3_ego0[:3, :3].T + ego1_SE3_ego0[:3, 3] - pts0).astype(np.float32)
    moving = slice(n_static, n_static + n_car)
    flow[moving, 1] += 1.0
    category = np.zeros(len(pts0), dtype=np.uint8)
    category[n_static:] = CATEGORY_TO_INDEX["REGULAR_VEHICLE"]
    instance = np.zeros(len(pts0), dtype=np.int64)
    instance[moving] = 1
    instance[n_static + n_car:] = 2
    pts1 = rng.uniform([-20, -20, 0], [20, 20, 2], (50, 3)).astype(np.float32)
    frames = [
        FrameSample(points=pts0, pose=pose0, ground_mask=np.zeros(len(pts0), bool), timestamp=seed * 10),
        FrameSample(points=pts1, pose=pose1, ground_mask=np.zeros(len(pts1), bool), timestamp=seed * 10 + 1),
    ]
    labels = FlowLabelSample(flow_total=flow, is_valid=np.ones(len(pts0), bool), category=category, instance=instance)
    return SceneFlowSample(frames=frames, labels=labels, log_id=f"log{seed % 2}", frame_interval_s=0.1)


class SampleList(Dataset):
    def __init__(self, n: int, offset: int = 0):
        self.samples = [make_sample(offset + i) for i in range(n)]
        self.epochs_seen: set[int] = set()

    def set_epoch(self, epoch: int) -> None:
        self.epochs_seen.add(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> SceneFlowSample:
        return self.samples[i]
