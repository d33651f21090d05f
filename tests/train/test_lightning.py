"""Training loop: fit, validation metric and checkpoints, exact resume, DDP on 2 CPU processes."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import lightning as L
import pytest
import torch

from deltaflow.data.dataset import collate
from deltaflow.ops.threads import thread_policy
from deltaflow.train.config import build_run_config
from deltaflow.train.datamodule import SceneFlowDataModule
from deltaflow.train.run import train
from tests.train.doubles import TINY_MODEL, SampleList

REPO = Path(__file__).resolve().parents[2]


def _config(tmp_path, **train):
    t = dict(accelerator="cpu", devices=1, max_epochs=3, lr=1e-2, min_lr=1e-3, warmup_epochs=0.5,
             output_dir=str(tmp_path), run_name="run", progress_bar=False, log_every_n_steps=1)
    t.update(train)
    return build_run_config({"model": TINY_MODEL, "data": {"batch_size": 2, "num_workers": 0}, "train": t})


def _data(cfg, val=True):
    return SceneFlowDataModule(cfg.data, None, num_frames=2, seed=cfg.train.seed, train_dataset=SampleList(8),
                               val_dataset=SampleList(3, offset=100) if val else None, collate_fn=collate)


class StopAt(L.Callback):
    """Simulates an interruption: stop (as a pre-emption would) once ``step`` optimiser steps are done."""

    def __init__(self, step):
        self.step = step

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step >= self.step:
            trainer.should_stop = True


def _fit(cfg, resume=None, val=True, callbacks=None):
    trainer, module = train(cfg, None, resume=resume, datamodule=_data(cfg, val), extra_callbacks=callbacks,
                            enable_model_summary=False, num_sanity_val_steps=0)
    return trainer, module


def test_fit_logs_val_metric_and_keeps_top_k_and_last(tmp_path):
    cfg = _config(tmp_path, save_top_k=2)
    trainer, module = _fit(cfg)
    assert trainer.global_step == 12                         # 8 samples / batch 2 × 3 epochs
    m = trainer.callback_metrics
    assert math.isfinite(float(m["val/dynamic_mean"])) and float(m["val/dynamic_mean"]) > 0
    assert math.isfinite(float(m["val/threeway_mean"]))
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("*.ckpt"))
    assert "last.ckpt" in ckpts and len(ckpts) == 3          # top-2 by the metric + last
    best = trainer.checkpoint_callback.best_model_score
    assert float(best) == pytest.approx(min(float(s) for s in trainer.checkpoint_callback.best_k_models.values()))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list((tmp_path / "run" / "tensorboard").rglob("events.out.tfevents.*"))
    acc = EventAccumulator(str(events[0]))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss", "train/loss_deflow", "train/loss_instance", "lr-Adam", "val/dynamic_mean",
            "val/threeway_mean", "val/loss"} <= tags
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert ck["hyper_parameters"]["config"]["model"] == TINY_MODEL
    assert any(k.startswith("model.net.") for k in ck["state_dict"])


def test_learning_rate_follows_the_schedule(tmp_path):
    cfg = _config(tmp_path, max_epochs=2, warmup_epochs=1.0)
    trainer, _ = _fit(cfg, val=False)
    sched = trainer.lr_scheduler_configs[0].scheduler
    # 8 steps: warm-up over 4, then cosine from 1e-2 to 1e-3 over steps 4..7 ; after the last step the
    # scheduler has advanced to step 8 (past the end: clamped to min_lr)
    assert sched.get_last_lr()[0] == pytest.approx(1e-3)


def _weights(module):
    return {k: v.clone() for k, v in module.model.state_dict().items()}


def test_resume_mid_epoch_equals_uninterrupted(tmp_path):
    # The "auto" thread policy picks each step's thread count from the load of the moment, and float sums
    # over 1 or 2 threads may differ in the last bit: with a neighbour test running, the three fits ran on
    # different counts and the weights differed (CI). Exact resume is a property at one thread count.
    with thread_policy("fixed"):
        full_cfg = _config(tmp_path / "a", max_steps=7)
        _, full = _fit(full_cfg)
        part_cfg = _config(tmp_path / "b", max_steps=7, checkpoint_every_n_steps=1)
        _fit(part_cfg, callbacks=[StopAt(3)])                 # interrupted inside epoch 0 (4 steps per epoch)
        last = tmp_path / "b" / "run" / "checkpoints" / "last.ckpt"
        at_3 = torch.load(last, weights_only=False)
        assert at_3["global_step"] == 3
        trainer, resumed = _fit(part_cfg, resume="last")
    assert trainer.global_step == 7
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # and the run did learn something different from its initialisation
    assert not torch.equal(a["net.0.weight"], at_3["state_dict"]["model.net.0.weight"])


DDP_SCRIPT = textwrap.dedent('''
    import sys, torch
    from pathlib import Path
    from tests.train.test_lightning import _config, _fit

    out = Path(sys.argv[1])
    cfg = _config(out, devices=2, max_steps=3, max_epochs=5)
    trainer, module = _fit(cfg)
    torch.save({k: v for k, v in module.model.named_parameters()}, out / f"rank{trainer.global_rank}.pt")
    torch.save(trainer.world_size, out / f"world{trainer.global_rank}.pt")
''')


@pytest.mark.slow
def test_ddp_two_cpu_processes_end_with_identical_weights(tmp_path):
    script = tmp_path / "ddp_run.py"
    script.write_text(DDP_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script), str(tmp_path)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert torch.load(tmp_path / "world0.pt") == 2 and torch.load(tmp_path / "world1.pt") == 2
    w0, w1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    assert w0.keys() == w1.keys()
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k


class KeepWeights(L.Callback):
    """The model's weights after every optimiser step (what an EMA of the steps averages)."""

    def __init__(self):
        self.steps = []

    def on_train_batch_end(self, trainer, module, *args):
        self.steps.append(_weights(module))


def test_ema_of_the_weights_is_what_the_checkpoint_holds(tmp_path):
    """train.ema_decay: the last checkpoint (hence deltaflow.load and the exported weights) holds the
    exponential moving average of the weights over the steps, a_k = d a_{k−1} + (1 − d) w_k from a_1 = w_1,
    and the trained module ends with it too; without it the checkpoint holds the last step's weights."""
    decay = 0.7
    keep = KeepWeights()
    cfg = _config(tmp_path, max_epochs=1, ema_decay=decay)
    _, module = _fit(cfg, val=False, callbacks=[keep])
    assert len(keep.steps) == 4
    ema = {k: v.clone() for k, v in keep.steps[0].items()}
    for w in keep.steps[1:]:
        for k, v in w.items():
            if v.is_floating_point():
                ema[k] = decay * ema[k] + (1 - decay) * v
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]
    name = next(k for k, v in keep.steps[-1].items() if v.is_floating_point() and v.ndim == 2)
    assert not torch.allclose(ema[name], keep.steps[-1][name])        # the test can tell the two apart
    for k, v in ema.items():
        if not v.is_floating_point():
            continue                     # batch norm's integer batch count is not an average
        assert torch.allclose(ck[f"model.{k}"].float(), v.float(), atol=1e-6), k
        assert torch.allclose(module.model.state_dict()[k].float(), v.float(), atol=1e-6), k
    with pytest.raises(ValueError, match="ema_decay"):
        _config(tmp_path, ema_decay=1.0)


class KeepStart(L.Callback):
    def on_train_start(self, trainer, module):
        self.start = _weights(module)


def test_frozen_batch_norm_keeps_its_statistics_and_trains_the_rest(tmp_path):
    """train.freeze_batchnorm: over epochs and validations (where Lightning sets every submodule's mode
    itself) the running statistics stay as they started, the other weights and the norms' affine train."""
    keep = KeepStart()
    _, module = _fit(_config(tmp_path, max_epochs=2, freeze_batchnorm=True), callbacks=[keep])
    end = module.model.state_dict()
    stats = [k for k in keep.start if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert stats
    for k in stats:
        assert torch.equal(end[k], keep.start[k]), k
    trained = [k for k in keep.start if k not in stats and not torch.equal(end[k], keep.start[k])]
    assert any(k.endswith(".weight") and keep.start[k].ndim == 1 for k in trained)   # a norm's scale
    assert any(keep.start[k].ndim >= 2 for k in trained)                            # a convolution
    # without it the statistics follow the batches
    keep = KeepStart()
    _, module = _fit(_config(tmp_path / "free", max_epochs=1), callbacks=[keep])
    assert not torch.equal(module.model.state_dict()[stats[0]], keep.start[stats[0]])
