"""LightningModule: a registered scene-flow model, its loss, the optimiser and validation metrics."""
from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch

from deltaflow.config import ConfigError
from deltaflow.data.batch import SceneFlowBatch
from deltaflow.losses import build_loss
from deltaflow.train.config import RunConfig
from deltaflow.train.schedule import build_scheduler

VAL_METRIC = "val/dynamic_mean"   # Mean Dynamic normalized EPE: top-k checkpoints are chosen by it
DYNAMIC_CLASSES = ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU")


class SceneFlowModule(L.LightningModule):
    """``config``: a validated RunConfig, or its plain dict (a checkpoint's ``hyper_parameters["config"]``,
    which is what is saved there either way)."""

    def __init__(self, config: RunConfig | dict[str, Any]):
        super().__init__()
        self.run_config = config if isinstance(config, RunConfig) else RunConfig.from_dict(config)
        # The plain dict, not the object: checkpoints stay readable without unpickling pydantic classes.
        self.save_hyperparameters({"config": self.run_config.to_dict()})
        from deltaflow.models.registry import build_model

        self.model = build_model(self.run_config.model)
        if not any(p.requires_grad for p in self.model.parameters()):
            name = self.run_config.model.name
            raise ConfigError(f"model {name!r} has no trainable weights (it optimises per frame or predicts ego "
                              f"motion): there is nothing to train; score it with `deltaflow eval DATA --model {name}`")
        self.loss_fn = build_loss(self.run_config.train.loss,
                                  point_cloud_range=getattr(self.run_config.model, "point_cloud_range", None))
        self._evaluator = None

    def forward(self, frames):
        return self.model(frames)

    def on_train_batch_start(self, batch, batch_idx: int) -> None:
        # every batch: Lightning sets each submodule's mode itself (around validation, at the start of fit)
        if self.run_config.train.freeze_batchnorm:
            for m in self.model.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()

    # --- training -------------------------------------------------------------------------
    def compute_loss(self, pred, batch: SceneFlowBatch):
        """The configured loss of a prediction: on the labels, or (SeFlow/TeFlow) on the batch's frames
        and self-supervision labels, never on ground-truth flow."""
        if self.loss_fn.self_supervised:
            return self.loss_fn(pred, batch)
        if batch.labels is None:
            raise ValueError(f"training batch of logs {batch.log_ids} has no flow labels")
        return self.loss_fn(pred, batch.labels, batch.frame_interval_s)

    def training_step(self, batch: SceneFlowBatch, batch_idx: int) -> torch.Tensor:
        pred = self.model(batch.frames)
        out = self.compute_loss(pred, batch)
        b = batch.frames.batch_size
        self.log("train/loss", out.total.detach(), prog_bar=True, batch_size=b)
        for name, value in out.terms.items():
            self.log(f"train/loss_{name}", value, batch_size=b)
        self.log("train/delta_voxels", float(pred.num_delta_voxels), batch_size=b)
        return out.total

    # --- validation -----------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        from deltaflow.metrics import SceneFlowEvaluator

        self._evaluator = SceneFlowEvaluator()

    def validation_step(self, batch: SceneFlowBatch, batch_idx: int) -> None:
        pred = self.model(batch.frames)
        if batch.labels is None:
            return  # validation scores ground truth only where it exists
        if not self.loss_fn.self_supervised:   # (validation samples carry no self-supervision labels)
            out = self.loss_fn(pred, batch.labels, batch.frame_interval_s)
            self.log("val/loss", out.total, batch_size=batch.frames.batch_size, sync_dist=True)
        self._evaluator.add_batch(pred, batch)

    def on_validation_epoch_end(self) -> None:
        ev = self._gather_evaluator()
        self._evaluator = None
        if ev is None or ev.num_frames == 0:
            return
        res = ev.compute()
        metrics = {
            VAL_METRIC: res["bucketed"]["dynamic"]["mean"],
            "val/threeway_mean": res["threeway"]["mean"],
        }
        for name in DYNAMIC_CLASSES:
            metrics[f"val/dynamic_{name}"] = res["bucketed"]["dynamic"].get(name, math.nan)
        # Every rank holds the merged figures: log them without another reduction.
        for key, value in metrics.items():
            v = float(value) if value is not None else math.nan
            self.log(key, v, prog_bar=key == VAL_METRIC, rank_zero_only=False, sync_dist=False)

    def _gather_evaluator(self):
        ev = self._evaluator
        if self.trainer is None or self.trainer.world_size == 1 or not torch.distributed.is_initialized():
            return ev
        gathered = [None] * self.trainer.world_size
        torch.distributed.all_gather_object(gathered, ev)
        merged = gathered[0]
        for other in gathered[1:]:
            merged.merge(other)
        return merged

    # --- optimisation ---------------------------------------------------------------------
    def configure_optimizers(self):
        cfg = self.run_config.train
        opt_cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
        optimizer = opt_cls(self.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        per_epoch = max(1, math.ceil(self._train_batches_per_epoch() / cfg.accumulate_grad_batches))
        total = per_epoch * self.trainer.max_epochs
        if self.trainer.max_steps > 0:
            total = min(total, self.trainer.max_steps)
        warmup = min(total, int(round(cfg.warmup_epochs * per_epoch))) if cfg.lr_schedule == "cosine" else 0
        step_size = max(1, int(round(cfg.lr_step_epochs * per_epoch)))
        scheduler = build_scheduler(optimizer, total, warmup, cfg.lr, cfg.min_lr, cfg.lr_schedule, step_size,
                                    cfg.lr_step_gamma)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _train_batches_per_epoch(self) -> int:
        # Not trainer.estimated_stepping_batches: it sets up the train loader before a checkpoint is
        # restored, and Lightning then never hands the loader its saved position (inexact resume).
        dm = self.trainer.datamodule
        if dm is not None and hasattr(dm, "train_batches_per_epoch"):
            return dm.train_batches_per_epoch()
        return int(self.trainer.estimated_stepping_batches) // max(1, self.trainer.max_epochs)
