"""What every scene-flow model offers: ``forward(Frames) → FlowPrediction`` and a numpy ``predict``."""
from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn

from deltaflow.data.batch import FlowPrediction, Frames, offsets_from_counts
from deltaflow.geometry import check_rigid
from deltaflow.models.blocks.residual_flow import EgoCompensation
from deltaflow.models.config import exact_frames_words
from deltaflow.ops.threads import forward_threads


class SceneFlowModel(nn.Module):
    """Base class. Subclasses set ``self.config`` (a ``ModelConfig``: ``num_frames``, and ``ego_precision``
    for ego-compensated models) and implement ``forward``; calling the model checks the batch's frame count
    against ``num_frames`` first."""

    config: object
    # Provenance of the trained weights (deltaflow.models.checkpoint.Weights); None = random initialisation.
    weights: object | None = None
    last_num_delta_voxels: int = 0

    @property
    def num_frames(self) -> int:
        return int(self.config.num_frames)

    @property
    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        for b in self.buffers():
            return b.device
        return torch.device("cpu")

    def forward(self, frames: Frames) -> FlowPrediction:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, frames: Frames, *args, **kwargs):
        if frames.num_frames != self.num_frames:
            exact = getattr(self.config, "exact_num_frames", None)
            exactly = f"; {self.config.name} is a {exact_frames_words(exact)}" if exact else ""
            raise ValueError(f"batch has {frames.num_frames} frames, model expects num_frames={self.num_frames}"
                             f"{exactly}")
        # The thread policy (deltaflow/ops/threads.py): on the CPU, a forward runs on the cores that
        # other processes leave free; torch's thread count is restored when it returns.
        if self.device.type != "cpu":
            return super().__call__(frames, *args, **kwargs)
        with forward_threads():
            return super().__call__(frames, *args, **kwargs)

    def ego_compensation(self, frames: Frames) -> EgoCompensation:
        """``frames`` in the ego frame of P_t at the config's ``ego_precision`` (the one place a forward reads it)."""
        return EgoCompensation(frames, self.config.ego_precision)

    def remember(self, out: FlowPrediction) -> None:
        """What ``predict`` keeps of its last call (``forward`` itself changes no state)."""
        self.last_num_delta_voxels = int(out.num_delta_voxels)

    @torch.no_grad()
    def predict(self, frames, poses, ground_masks=None) -> np.ndarray:
        """Total flow (N_{t−1}, 3) float32 of ``frames[-2]`` moving it to time t, ego motion included.

        ``frames``: list of (N_i, 3) arrays oldest → newest (the last is P_t), each in its own ego
        frame; ``poses``: the matching 4×4 ego→world matrices; ``ground_masks``: optional list of (N_i,)
        bool (ground points get ego flow only). Points with NaN/Inf coordinates are left out of the
        network; their output rows are NaN and a warning reports how many were dropped per frame.
        """
        batch = frames_from_numpy(frames, poses, ground_masks, self.num_frames,
                                  exact=getattr(self.config, "exact_num_frames", None) is not None)
        was_training = self.training
        self.eval()
        try:
            out = self(batch.to(self.device))
        finally:
            self.train(was_training)
        self.remember(out)
        return nan_where_not_finite(out.flow_total.float().cpu().numpy(), frames[-2])


def nan_where_not_finite(flow: np.ndarray, points) -> np.ndarray:
    """``flow`` with NaN rows where the input point (any column of x, y, z) was NaN/Inf: such points are
    left out of the network (``frames_from_numpy``), and their flow is unknown."""
    bad = ~np.isfinite(np.asarray(points, dtype=np.float64)[:, :3]).all(axis=1)
    if bad.any():
        flow[bad] = np.nan
    return flow


def frames_from_numpy(frames, poses, ground_masks, num_frames: int, exact: bool = False) -> Frames:
    """Validate one sample given as numpy lists and build a batch of one (``exact``: the model takes this
    number of frames and no other, so loading it with another is no advice)."""
    if not isinstance(frames, (list, tuple)) or not isinstance(poses, (list, tuple, np.ndarray)):
        raise TypeError("frames and poses must be lists (oldest → newest)")
    if len(frames) != len(poses):
        raise ValueError(f"got {len(frames)} frames but {len(poses)} poses: pass one 4×4 ego→world pose per frame")
    if len(frames) != num_frames:
        hint = ("duplicate the oldest frame (and its pose) to pad a short history, as the training data does"
                if len(frames) < num_frames else f"pass only the last {num_frames} frames")
        other = "" if exact else f", or load the model with num_frames={len(frames)}"
        raise ValueError(f"the model takes num_frames={num_frames} frames (oldest → newest, P_t last), got "
                         f"{len(frames)}: {hint}{other}")
    if ground_masks is not None and len(ground_masks) != len(frames):
        raise ValueError(f"got {len(ground_masks)} ground masks for {len(frames)} frames")
    pts, gms, mats = [], [], []
    for i, (p, T) in enumerate(zip(frames, poses)):
        name = f"frame {i} of {len(frames)}" + (" (P_t)" if i == len(frames) - 1 else
                                                 " (P_t-1)" if i == len(frames) - 2 else "")
        p = np.asarray(p)
        if p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(f"{name}: points must have shape (N, 3), got {p.shape}")
        p = p[:, :3].astype(np.float32)
        mats.append(check_rigid(T, f"pose of {name}"))
        finite = np.isfinite(p).all(axis=1)
        if not finite.all():
            warnings.warn(f"{name}: {int((~finite).sum())} points with NaN/Inf coordinates were dropped "
                          f"(their flow is NaN)", stacklevel=3)
        gm = np.zeros(len(p), dtype=bool) if ground_masks is None else np.asarray(ground_masks[i], dtype=bool)
        if gm.shape != (len(p),):
            raise ValueError(f"{name}: ground mask has shape {gm.shape}, expected ({len(p)},)")
        # Non-finite points stay in P_{t−1} (one output row per input row) but are masked out.
        gms.append(gm | ~finite)
        pts.append(np.where(finite[:, None], p, 0.0).astype(np.float32))
    return Frames(
        points=[torch.from_numpy(p) for p in pts],
        offsets=[offsets_from_counts([len(p)]) for p in pts],
        poses=torch.from_numpy(np.stack(mats)[None]),
        ground_mask=[torch.from_numpy(g) for g in gms],
    )
