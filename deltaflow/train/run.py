"""Build the Lightning Trainer from a TrainConfig and run a training (the ``deltaflow train`` command).

A run lives in ``<train.output_dir>/<train.run_name>``: its checkpoints (:mod:`deltaflow.train.checkpoints`)
and ``tensorboard/version_0``, the run's one TensorBoard run, which a resume continues. Every check that
can refuse a run happens before the trainer exists; Lightning's tips and banners are kept out of the
output during the training only (:func:`quiet_lightning`).
"""
from __future__ import annotations

import logging
import re
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import LearningRateMonitor
from lightning.pytorch.loggers import TensorBoardLogger

from deltaflow.train.checkpoints import (
    TENSORBOARD_VERSION, AtomicCheckpointIO, LastCheckpoint, NothingToTrain, Progress, TopKCheckpoint,
    check_resume, check_run_folder, last_checkpoint, load_init_weights, resolve_resume, run_dir, tensorboard_dir,
)
from deltaflow.train.config import RunConfig
from deltaflow.train.datamodule import SceneFlowDataModule
from deltaflow.train.module import VAL_METRIC, SceneFlowModule
from deltaflow.train.progress import StepProgress
from deltaflow.train.thread_policy import ThreadPolicyCallback

__all__ = ["NothingToTrain", "Progress", "build_trainer", "check_run_folder", "find_last_checkpoint_callback",
           "last_checkpoint", "quiet_lightning", "resolve_resume", "run_dir", "tensorboard_dir", "train"]

def _uses_gpu(accelerator: str) -> bool:
    return accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())


def _num_devices(config: RunConfig) -> int:
    t = config.train
    if t.devices != "auto":
        return t.devices
    return torch.cuda.device_count() if _uses_gpu(t.accelerator) else 1


def world_size(config: RunConfig) -> int:
    return _num_devices(config) * config.train.num_nodes


# --- quiet Lightning -----------------------------------------------------------------------------
# Lightning's messages that are not the user's business (tips, banners, hints about data loader workers
# or logging intervals we chose, its own deprecations); our own lines say what matters.
_QUIET_WARNINGS = (
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),
    (r"The number of training batches \(\d+\) is smaller than the logging interval", UserWarning),
    (r"The '\w+' does not have many workers", UserWarning),
    (r"Checkpoint directory .* exists and is not empty", UserWarning),
    (r"Consider setting `persistent_workers=True`", UserWarning),
)
_QUIET_INFO = re.compile(r"💡 Tip:|[GTH]PU available:|LOCAL_RANK: \d+ - CUDA_VISIBLE_DEVICES|`Trainer\(\w+=[\d.]+\)` "
                         r"was configured so|Restoring states from the checkpoint|Restored all states from the "
                         r"checkpoint|Loading `train_dataloader` to estimate|`weights_only` was not set")
_QUIET_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda",
                  "lightning.pytorch.trainer.connectors.checkpoint_connector")


class _DropLightningChatter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not _QUIET_INFO.search(record.getMessage())


@contextmanager
def quiet_lightning() -> Iterator[None]:
    """Drop the messages above for the duration of the block only (warning filters and logger filters
    are restored afterwards)."""
    drop = _DropLightningChatter()
    loggers = [logging.getLogger(name) for name in _QUIET_LOGGERS]
    with warnings.catch_warnings():
        for message, category in _QUIET_WARNINGS:
            warnings.filterwarnings("ignore", message=message, category=category)
        for lg in loggers:
            lg.addFilter(drop)
        try:
            yield
        finally:
            for lg in loggers:
                lg.removeFilter(drop)


# --- the trainer ---------------------------------------------------------------------------------
def build_trainer(config: RunConfig, has_val: bool, extra_callbacks: list | None = None,
                  resume_step: int | None = None, **overrides) -> L.Trainer:
    """Trainer with DDP when several devices/nodes are asked for (gloo on CPU, NCCL on GPU; SLURM is
    detected by Lightning), top-k checkpoints by val Mean Dynamic normalized EPE, the resumable
    last.ckpt and the run's TensorBoard log (``resume_step``: a resume, whose later steps a killed run
    may have logged already: TensorBoard hides those). ``overrides`` go to ``L.Trainer`` (tests, benchmarks)."""
    t = config.train
    out = run_dir(config)
    gpu = _uses_gpu(t.accelerator)
    n_dev = _num_devices(config)
    distributed = n_dev * t.num_nodes > 1
    sync_bn = t.sync_batchnorm and distributed and gpu
    if t.sync_batchnorm and distributed and not gpu:
        warnings.warn("sync_batchnorm needs GPUs (torch's SyncBatchNorm has no CPU kernel): CPU ranks use "
                      "their own batch statistics; DDP still broadcasts rank 0's running stats each step",
                      stacklevel=2)
    callbacks = [LearningRateMonitor(logging_interval="step"), ThreadPolicyCallback(),
                 StepProgress(t.progress_every_n_steps, bar=None if t.progress_bar else False), *(extra_callbacks or [])]
    if has_val:
        callbacks.append(TopKCheckpoint(
            dirpath=last_checkpoint(config).parent, filename="epoch{epoch:03d}-step{step:07d}-dyn{val/dynamic_mean:.4f}",
            auto_insert_metric_name=False, monitor=VAL_METRIC, mode="min", save_top_k=t.save_top_k,
            save_on_train_epoch_end=False,   # ranked when validation has produced the metric, never before
        ))
    if t.ema_decay is not None:
        from lightning.pytorch.callbacks import EMAWeightAveraging

        callbacks.append(EMAWeightAveraging(decay=t.ema_decay))
    callbacks.append(LastCheckpoint(last_checkpoint(config), t.checkpoint_every_n_steps, t.checkpoint_every_minutes))
    logger = TensorBoardLogger(save_dir=str(out), name="tensorboard", version=TENSORBOARD_VERSION,
                               default_hp_metric=False, purge_step=resume_step)
    kwargs = dict(
        default_root_dir=str(out),
        max_epochs=t.max_epochs,
        max_steps=t.max_steps,
        accelerator="gpu" if gpu else "cpu",
        devices=n_dev,
        num_nodes=t.num_nodes,
        strategy="ddp" if distributed else "auto",
        sync_batchnorm=sync_bn,
        precision=t.precision,
        gradient_clip_val=t.gradient_clip,
        gradient_clip_algorithm="norm",
        accumulate_grad_batches=t.accumulate_grad_batches,
        check_val_every_n_epoch=t.val_every_n_epochs,
        limit_val_batches=t.limit_val_batches if has_val else 0,
        log_every_n_steps=t.log_every_n_steps,
        logger=logger,
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=False,   # StepProgress: steps of the whole run, and log lines off a terminal
        deterministic=t.deterministic,
        # Our samplers shard over ranks themselves (no padded duplicates in validation).
        use_distributed_sampler=False,
    )
    kwargs.update(overrides)
    return L.Trainer(**kwargs)


def find_last_checkpoint_callback(trainer: L.Trainer) -> LastCheckpoint | None:
    return next((c for c in trainer.callbacks if isinstance(c, LastCheckpoint)), None)


def train(config: RunConfig, data_dir: str | Path | None, resume: str | Path | None = None,
          init: str | Path | None = None, datamodule: SceneFlowDataModule | None = None,
          extra_callbacks: list | None = None, echo: Callable[[str], None] | None = None,
          **trainer_overrides) -> tuple[L.Trainer, SceneFlowModule]:
    """Seed, build module + data + trainer, fit. ``resume``: ``last`` or a training checkpoint to continue;
    ``init``: a checkpoint whose model weights start a new training. Every check that can refuse the
    run happens before the trainer exists (nothing written). ``echo`` gets one-line notes."""
    echo = echo or (lambda line: None)
    if resume is not None and init is not None:
        raise ValueError("--resume continues a training and --init starts a new one from weights: give only one")
    ckpt = resolve_resume(config, resume)
    if resume is not None and ckpt is None:
        echo(f"no {last_checkpoint(config)} yet: starting a fresh training")
    progress = None if ckpt is None else check_resume(config, ckpt)
    L.seed_everything(config.train.seed, workers=True, verbose=False)
    module = SceneFlowModule(config)
    if init is not None:
        echo(load_init_weights(module, init))
    if datamodule is None:
        datamodule = SceneFlowDataModule(config.data, data_dir, config.model.num_frames,
                                         seed=config.train.seed)
    datamodule.check_train_data(world_size(config))
    if progress is not None:
        echo(f"resuming {ckpt} ({progress})")
    with quiet_lightning():
        trainer = build_trainer(config, has_val=datamodule.val_dataset is not None, extra_callbacks=extra_callbacks,
                                resume_step=None if progress is None else progress.step, **trainer_overrides)
        trainer.fit(module, datamodule=datamodule, ckpt_path=None if ckpt is None else str(ckpt))
    return trainer, module
