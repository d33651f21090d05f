"""Torch Dataset over preprocessed log files → :class:`SceneFlowSample`, and the batch collate.

A sample for frame position i of a log holds ``num_frames`` frames, oldest → newest, in numeric time
order: history i−N+2 … i, then i+1 (= P_t); the labels belong to frame i (= P_{t−1}, ``frames[-2]``).
History before the start of a log is clamped to the first frame (it is repeated), as the reference
does; so is history before the start of a segment of a log split by a gap in its sweeps, and no
sample pairs frames across such a gap. Each frame keeps its points in its own ego frame with its own
``world_SE3_ego`` pose (the model compensates ego motion in float64); ground masks are included and
ground points are NOT removed.

``index``: ``"flow"`` frames with labels, ``"eval"`` eval frames (official masks, else every 5th),
``"all"`` every frame with a successor in its segment (labels None where absent, e.g. the test split),
``"ssl"`` frames with self-supervision labels (``deltaflow label``).

``self_supervised=True`` (SeFlow/TeFlow training): every frame of a sample carries its
self-supervision labels (``FrameSample.dynamic`` / ``cluster``) and no ground-truth flow is read,
even where the file has it (``labels`` is None).
"""
from __future__ import annotations

import logging
import os

import numpy as np
import torch
from torch.utils.data import Dataset

from deltaflow.data import schema
from deltaflow.data.augment import AugmentConfig, augment_sample
from deltaflow.data.batch import (
    FlowLabels, FlowLabelSample, Frames, FrameSample, SceneFlowBatch, SceneFlowSample, offsets_from_counts,
)
from deltaflow.data.h5io import DEFAULT_FRAME_INTERVAL_S, LogReader
from deltaflow.data.index import build_index

log = logging.getLogger(__name__)


class SceneFlowDataset(Dataset):
    def __init__(self, paths_or_dir, num_frames: int, index: str = "flow",
                 augment: AugmentConfig | None = None, seed: int = 0, self_supervised: bool = False):
        if num_frames < 2:
            raise ValueError(f"num_frames must be >= 2 (P_t-1 and P_t), got {num_frames}")
        if index not in ("flow", "eval", "all", "ssl"):
            raise ValueError(f"index must be 'flow', 'eval', 'all' or 'ssl', got {index!r}")
        self.num_frames = num_frames
        self.index_kind = index
        self.augment = augment
        self.seed = seed
        self.self_supervised = self_supervised
        self.epoch = 0
        self.frame_index = build_index(paths_or_dir)
        entries = self.frame_index.entries(index)
        # A sample needs P_t in the same segment: drop the last frame of each log and of each segment.
        self.entries = [(li, fi) for li, fi in entries if self.frame_index.logs[li].has_successor(fi)]
        for lf in self.frame_index.logs:
            if lf.is_reference_layout:
                log.info("%s: reference-layout file without a frame rate; using %.3f s per frame",
                         lf.path, DEFAULT_FRAME_INTERVAL_S)
                log.warning("%s: reference-layout file: AV2 points there are in the up-LiDAR frame while poses "
                            "are ego poses; preprocess the raw log with deltaflow for ego-frame points", lf.path)
        self._readers: dict[int, LogReader] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.entries)

    def __getstate__(self) -> dict:
        # Open HDF5 handles do not pickle (spawned DataLoader workers): each worker reopens its own.
        state = self.__dict__.copy()
        state["_readers"] = {}
        return state

    def set_epoch(self, epoch: int) -> None:
        """Augmentations are seeded by (seed, epoch, item index)."""
        self.epoch = int(epoch)

    def _reader(self, li: int) -> LogReader:
        if os.getpid() != self._pid:  # a DataLoader worker: never share HDF5 handles across fork
            self._readers, self._pid = {}, os.getpid()
        r = self._readers.get(li)
        if r is None:
            r = LogReader(self.frame_index.logs[li].path, warn_reference_frame=False)
            self._readers[li] = r
        return r

    def frame_positions(self, fi: int, li: int = 0) -> list[int]:
        """Positions of the frames of a sample whose labelled frame is ``fi`` in log ``li`` (history
        clamped at the start of its segment)."""
        return self.frame_index.logs[li].history_positions(fi, self.num_frames)

    def __getitem__(self, item: int) -> SceneFlowSample:
        li, fi = self.entries[item]
        lf = self.frame_index.logs[li]
        r = self._reader(li)
        frames = []
        for pos in self.frame_positions(fi, li):
            ts = lf.timestamps[pos]
            points = r.read(ts, schema.LIDAR).astype(np.float32, copy=False)
            ground = r.read(ts, schema.GROUND_MASK).astype(bool, copy=False) if r.has(ts, schema.GROUND_MASK) \
                else np.zeros(len(points), dtype=bool)
            frame = FrameSample(points=points, pose=r.read(ts, schema.POSE).astype(np.float64),
                                ground_mask=ground, timestamp=int(ts))
            if self.self_supervised:
                frame.dynamic, frame.cluster = self._ssl_labels(r, ts, len(points))
            frames.append(frame)
        ts = lf.timestamps[fi]
        labels = None
        if r.has(ts, schema.FLOW) and not self.self_supervised:
            labels = FlowLabelSample(
                flow_total=r.read(ts, schema.FLOW).astype(np.float32, copy=False),
                is_valid=r.read(ts, schema.FLOW_IS_VALID).astype(bool, copy=False),
                category=r.read(ts, schema.FLOW_CATEGORY).astype(np.uint8, copy=False),
                instance=r.read(ts, schema.FLOW_INSTANCE).astype(np.int64),
            )
        eval_mask = r.read(ts, schema.EVAL_MASK).astype(bool) if r.has(ts, schema.EVAL_MASK) else None
        sample = SceneFlowSample(frames=frames, labels=labels, log_id=lf.log_id,
                                 frame_interval_s=lf.frame_interval_s, eval_mask=eval_mask)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, item])
            sample = augment_sample(sample, self.augment, rng)
        return sample

    def _ssl_labels(self, r: LogReader, ts: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        if not r.has(ts, schema.SSL_DYNAMIC):
            raise ValueError(f"{r.path}: frame {ts} has no self-supervision labels ({schema.SSL_DYNAMIC}): "
                             f"run `deltaflow label {r.path.parent}` first")
        dynamic = r.read(ts, schema.SSL_DYNAMIC).astype(bool)
        cluster = r.read(ts, schema.SSL_CLUSTER).astype(np.int64) if r.has(ts, schema.SSL_CLUSTER) \
            else np.zeros(n, dtype=np.int64)
        for name, arr in ((schema.SSL_DYNAMIC, dynamic), (schema.SSL_CLUSTER, cluster)):
            if arr.shape != (n,):
                raise ValueError(f"{r.path}: frame {ts}: {name} has shape {arr.shape} but {schema.LIDAR} has {n} points")
        return dynamic, cluster


def collate(samples: list[SceneFlowSample]) -> SceneFlowBatch:
    """Concatenate points per frame with batch offsets (no padding)."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    F = len(samples[0].frames)
    if any(len(s.frames) != F for s in samples):
        raise ValueError("collate: samples have different numbers of frames")
    dt = samples[0].frame_interval_s
    if any(abs(s.frame_interval_s - dt) > 1e-9 for s in samples):
        raise ValueError(f"collate: samples mix frame intervals {sorted({s.frame_interval_s for s in samples})}")
    points, offsets, ground = [], [], []
    for f in range(F):
        fr = [s.frames[f] for s in samples]
        points.append(torch.from_numpy(np.concatenate([x.points for x in fr]).astype(np.float32, copy=False)))
        offsets.append(offsets_from_counts([len(x.points) for x in fr]))
        ground.append(torch.from_numpy(np.concatenate([x.ground_mask for x in fr]).astype(bool, copy=False)))
    poses = torch.from_numpy(np.stack([np.stack([fr.pose for fr in s.frames]) for s in samples]).astype(np.float64))
    labels = None
    if all(s.labels is not None for s in samples):
        ls = [s.labels for s in samples]
        labels = FlowLabels(
            flow_total=torch.from_numpy(np.concatenate([x.flow_total for x in ls]).astype(np.float32, copy=False)),
            is_valid=torch.from_numpy(np.concatenate([x.is_valid for x in ls])),
            category=torch.from_numpy(np.concatenate([x.category for x in ls]).astype(np.int64)),
            instance=torch.from_numpy(np.concatenate([x.instance for x in ls]).astype(np.int64)),
        )
    eval_mask = None
    if all(s.eval_mask is not None for s in samples):
        eval_mask = torch.from_numpy(np.concatenate([s.eval_mask for s in samples]))
    timestamps = torch.tensor([[fr.timestamp for fr in s.frames] for s in samples], dtype=torch.int64)
    dynamic = cluster = None
    if all(fr.dynamic is not None for s in samples for fr in s.frames):
        dynamic = [torch.from_numpy(np.concatenate([s.frames[f].dynamic for s in samples]).astype(bool))
                   for f in range(F)]
        cluster = [torch.from_numpy(np.concatenate([s.frames[f].cluster for s in samples]).astype(np.int64))
                   for f in range(F)]
    return SceneFlowBatch(
        frames=Frames(points=points, offsets=offsets, poses=poses, ground_mask=ground, dynamic=dynamic,
                      cluster=cluster),
        labels=labels, log_ids=[s.log_id for s in samples], timestamps=timestamps,
        frame_interval_s=dt, eval_mask=eval_mask,
    )
