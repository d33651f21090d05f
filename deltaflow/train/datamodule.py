"""LightningDataModule over preprocessed HDF5 logs (one file per log, SPEC §5)."""
from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
from torch.utils.data import DataLoader, Dataset

from deltaflow.train.config import DataConfig
from deltaflow.train.sampler import EpochIndexedDataset, ResumableDataLoader, ShardedEpochSampler

log = logging.getLogger(__name__)


def resolve_split_dir(data_dir: str | Path | None, split: str) -> Path:
    """``split`` relative to ``data_dir`` unless absolute; must exist."""
    path = Path(split)
    if not path.is_absolute():
        if data_dir is None:
            raise FileNotFoundError(f"data split {split!r} is relative but no --data directory was given")
        path = Path(data_dir) / split
    if not path.exists():
        raise FileNotFoundError(f"data split folder {path} does not exist (set data.train / data.val)")
    return path


class SceneFlowDataModule(L.LightningDataModule):
    """Train/val loaders: seeded per-epoch shuffling sharded over ranks, resumable mid-epoch.

    ``train_dataset`` / ``val_dataset`` may be given directly (any map-style dataset of
    ``SceneFlowSample``; then no validation unless ``val_dataset`` is given too); otherwise they are read
    from ``data_dir`` with ``SceneFlowDataset``.
    """

    def __init__(self, config: DataConfig, data_dir: str | Path | None, num_frames: int, seed: int = 0,
                 train_dataset: Dataset | None = None, val_dataset: Dataset | None = None, collate_fn=None):
        super().__init__()
        self.config = config
        self.data_dir = None if data_dir is None else Path(data_dir)
        self.num_frames = num_frames
        self.seed = seed
        self.train_dataset = train_dataset
        self.val_dataset = val_dataset
        self._collate = collate_fn

    def _collate_fn(self):
        if self._collate is None:
            from deltaflow.data.dataset import collate

            self._collate = collate
        return self._collate

    def setup(self, stage: str | None = None) -> None:
        if self.train_dataset is not None:
            return  # datasets given by the caller: nothing is read from data_dir
        from deltaflow.data.dataset import SceneFlowDataset

        cfg = self.config
        if self.train_dataset is None and stage in (None, "fit"):
            self.train_dataset = SceneFlowDataset(
                resolve_split_dir(self.data_dir, cfg.train), self.num_frames, index=cfg.train_index,
                augment=cfg.augment, seed=self.seed, self_supervised=cfg.train_index == "ssl",
            )
        if self.val_dataset is None and cfg.val is not None:
            self.val_dataset = SceneFlowDataset(
                resolve_split_dir(self.data_dir, cfg.val), self.num_frames, index=cfg.val_index,
                augment=None, seed=self.seed,
            )
            if len(self.val_dataset) == 0 and cfg.train_index == "ssl":
                # Self-supervised training on own logs: validation scores ground truth only where some
                # exists; a split without any is no validation (not a failed one).
                log.warning("%s: no frames with ground-truth flow to validate on: training without validation",
                            resolve_split_dir(self.data_dir, cfg.val))
                self.val_dataset = None

    def _rank_world(self) -> tuple[int, int]:
        t = self.trainer
        return (t.global_rank, t.world_size) if t is not None else (0, 1)

    def _loader_kwargs(self) -> dict:
        w = self.config.num_workers
        return dict(collate_fn=self._collate_fn(), num_workers=w, persistent_workers=w > 0)

    def _train_sampler(self) -> ShardedEpochSampler:
        rank, world = self._rank_world()
        return ShardedEpochSampler(len(self.train_dataset), self.config.batch_size, seed=self.seed,
                                      shuffle=True, drop_last=True, rank=rank, world_size=world, encode_epoch=True)

    def train_batches_per_epoch(self) -> int:
        """Batches per epoch and rank (the LR schedule's length), without building a loader."""
        self.setup("fit")
        return self._train_sampler().batches_per_epoch()

    def check_train_data(self, world_size: int | None = None) -> None:
        """Raise, before any training, when the training split cannot give one step of labelled samples."""
        self.setup("fit")
        _check_labels(self.train_dataset, self.config)
        world = self._rank_world()[1] if world_size is None else world_size
        n = len(self.train_dataset)
        if n < self.config.batch_size * world:
            raise ValueError(f"{n} training samples are fewer than one step of {self.config.batch_size} × {world} "
                             f"ranks: lower data.batch_size or add data")

    def train_dataloader(self) -> DataLoader:
        self.check_train_data()
        sampler = self._train_sampler()
        return ResumableDataLoader(EpochIndexedDataset(self.train_dataset), sampler, self._trained_batches_this_epoch,
                                   **self._loader_kwargs())

    def val_dataloader(self) -> DataLoader | list:
        if self.val_dataset is None:
            return []
        rank, world = self._rank_world()
        sampler = ShardedEpochSampler(len(self.val_dataset), self.config.val_batch_size, shuffle=False,
                                      drop_last=False, rank=rank, world_size=world)
        return DataLoader(self.val_dataset, batch_size=self.config.val_batch_size, sampler=sampler,
                          **self._loader_kwargs())

    def _trained_batches_this_epoch(self) -> int:
        # `processed` counts batches whose training step ran, also while on_train_batch_end saves.
        return int(self.trainer.fit_loop.epoch_loop.batch_progress.current.processed)


def _check_labels(dataset: Dataset, config: DataConfig) -> None:
    """A split read from logs (not given in memory) must have ground-truth flow on every training frame:
    say so when logs have none (the AV2 test split, ``deltaflow preprocess folder``), rather than
    "0 training samples" or a failed batch hours later."""
    index = getattr(dataset, "frame_index", None)
    if index is None:
        return
    logs = index.logs
    where = logs[0].path.parent if logs else config.train
    frames = sum(len(lf.timestamps) for lf in logs)
    if config.train_index == "ssl":
        labelled = sum(sum(lf.has_ssl) for lf in logs)
        if labelled == 0:
            raise ValueError(f"{where}: no self-supervision labels in its {len(logs)} log(s) ({frames} frames): "
                             f"run `deltaflow label {where}` (or preprocess with --self-supervised) first")
        unlabelled = [lf.log_id for lf in logs if not any(lf.has_ssl)]
        if unlabelled:   # training on some of the logs only would be a silent choice
            names = ", ".join(unlabelled[:3]) + (" …" if len(unlabelled) > 3 else "")
            raise ValueError(f"{where}: {len(unlabelled)} of its {len(logs)} logs have no self-supervision labels "
                             f"({names}): run `deltaflow label {where}` (it labels only the logs that need it)")
        if len(dataset) == 0:
            raise ValueError(f"{where}: none of the {labelled} self-labelled frames has a labelled next frame "
                             f"in its log: training needs logs of at least two consecutive sweeps")
        return
    labelled = sum(sum(lf.has_flow) for lf in logs)
    if labelled == 0:
        raise ValueError(
            f"{where}: no ground-truth flow in its {len(logs)} log(s) ({frames} frames), and training needs it: "
            f"these are unannotated logs (such as the AV2 test split or `deltaflow preprocess folder` output); "
            f"point data.train at logs that `deltaflow preprocess av2` made from annotated logs"
        )
    unlabelled = [(li, fi) for li, fi in getattr(dataset, "entries", []) if not logs[li].has_flow[fi]]
    if unlabelled:
        li, fi = unlabelled[0]
        raise ValueError(
            f"{where}: {len(unlabelled)} of the {len(dataset)} frames of data.train_index={config.train_index} "
            f"have no ground-truth flow (first: {logs[li].path.name} frame {logs[li].timestamps[fi]}): "
            f"use data.train_index=flow to train on the {labelled} labelled frames"
        )
    if len(dataset) == 0:
        raise ValueError(
            f"{where}: none of the {labelled} labelled frames has a next frame in its log to pair with: "
            f"training needs logs of at least two consecutive labelled sweeps"
        )
