"""A run's checkpoints and log: one resumable last.ckpt refreshed by time, steps and epoch ends; a kill
loses only what came after it; a resume continues the same TensorBoard run at the right epoch and
step; Lightning's chatter stays out of the output."""
from __future__ import annotations

import logging
import time
import warnings
from contextlib import nullcontext

import lightning as L
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from deltaflow.train.checkpoints import Progress
from deltaflow.train.run import train
from tests.train.test_lightning import _config, _data, _fit, _weights


@pytest.fixture(autouse=True)
def _same_threads_every_step():
    """These tests compare a resumed run's weights with an uninterrupted one's bit for bit: under the
    adaptive policy each step's thread count (hence the order of float sums) follows the host's load."""
    from deltaflow.ops.threads import thread_policy

    with thread_policy("fixed"):
        yield


class Kill(L.Callback):
    """A kill (no graceful stop, no save) once ``step`` optimiser steps are done."""

    def __init__(self, step):
        self.step = step

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step >= self.step:
            raise RuntimeError("killed")


class SeenAtStart(L.Callback):
    def on_train_start(self, trainer, pl_module):
        self.epoch, self.step = trainer.current_epoch, trainer.global_step


def _ckpt_files(tmp_path, run="run"):
    return sorted(p.name for p in (tmp_path / run / "checkpoints").iterdir())


def _next_second():
    """TensorBoard reads a folder's event files in name order: the second each was opened, then a
    per-process counter (not zero-padded). Two runs in one process and one second would read out of order."""
    opened = int(time.time())
    while int(time.time()) == opened:
        time.sleep(0.05)


def _scalars(tmp_path, tag, run="run"):
    acc = EventAccumulator(str(tmp_path / run / "tensorboard" / "version_0"))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def test_default_refreshes_last_every_ten_minutes():
    assert _config("unused").train.checkpoint_every_minutes == 10.0


def test_exactly_one_last_checkpoint_and_one_tensorboard_run(tmp_path):
    cfg = _config(tmp_path, max_epochs=2, save_top_k=2, checkpoint_every_n_steps=1)
    _fit(cfg)
    _fit(_config(tmp_path, max_epochs=3, save_top_k=2, checkpoint_every_n_steps=1), resume="last")
    files = _ckpt_files(tmp_path)
    assert files.count("last.ckpt") == 1 and len(files) == 3, files      # last + top-2, no last-v1 / latest-step
    assert not any(f.startswith(("last-", "latest")) for f in files)
    assert [p.name for p in (tmp_path / "run" / "tensorboard").iterdir()] == ["version_0"]
    last = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert Progress.of_checkpoint(last) == Progress(step=12, epochs=3)
    from deltaflow.models.checkpoint import split_checkpoint   # what deltaflow.load reads

    assert split_checkpoint(last, tmp_path / "last.ckpt").config == {"name": "tiny_test", "num_frames": 2}


@pytest.mark.parametrize("minutes, saved_at", [(1e-6, 2), (10.0, None)])
def test_a_kill_loses_only_what_came_after_the_timed_checkpoint(tmp_path, minutes, saved_at):
    """Every minute-based refresh is a batch-end save: the resume is exact. With the 10-minute default a
    kill inside the first epoch (seconds here) leaves nothing yet."""
    cfg = _config(tmp_path / "b", max_steps=7, checkpoint_every_minutes=minutes)
    with pytest.raises(RuntimeError, match="killed"):
        _fit(cfg, callbacks=[Kill(3)])                     # killed after step 3, before it was saved
    last = tmp_path / "b" / "run" / "checkpoints" / "last.ckpt"
    if saved_at is None:
        assert not last.exists()
        return
    assert torch.load(last, weights_only=False)["global_step"] == saved_at
    _, resumed = _fit(cfg, resume="last")
    _, full = _fit(_config(tmp_path / "a", max_steps=7))
    a, b = _weights(full), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_no_checkpoint_inside_a_gradient_accumulation(tmp_path):
    """Two batches per step: a timed refresh after the first batch of a step would lose its gradients."""
    cfg = _config(tmp_path / "b", max_steps=5, accumulate_grad_batches=2, checkpoint_every_minutes=1e-6)
    with pytest.raises(RuntimeError, match="killed"):
        _fit(cfg, callbacks=[Kill(3)])                     # batch 5 accumulates, batch 6 steps (3) and is killed
    last = torch.load(tmp_path / "b" / "run" / "checkpoints" / "last.ckpt", weights_only=False)
    assert last["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]["batches_done"] == 4
    _, resumed = _fit(cfg, resume="last")
    _, full = _fit(_config(tmp_path / "a", max_steps=5, accumulate_grad_batches=2))
    a, b = _weights(full), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_continues_the_tensorboard_run_without_repeated_steps(tmp_path):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog

    cfg = _config(tmp_path, max_steps=10, checkpoint_every_n_steps=5, checkpoint_every_minutes=None)
    with pytest.raises(RuntimeError, match="killed"):
        _fit(cfg, callbacks=[Kill(7)])                     # logged 6 steps (0-5), last saved after step 5
    assert [s for s, _ in _scalars(tmp_path, "train/loss")] == [0, 1, 2, 3, 4, 5]
    _next_second()
    seen = SeenAtStart()
    trainer, _ = _fit(cfg, resume="last", callbacks=[seen])
    assert (seen.epoch, seen.step) == (1, 5) and trainer.global_step == 10
    assert [s for s, _ in _scalars(tmp_path, "train/loss")] == list(range(10))
    epoch_at = {s: int(e) for s, e in _scalars(tmp_path, "epoch")}          # the epoch of each logged step
    assert [epoch_at[s] for s in (3, 4, 5, 7, 8)] == [0, 1, 1, 1, 2]
    # the resumed writer tells TensorBoard to hide what the killed run logged from step 5 on
    newest = sorted((tmp_path / "run" / "tensorboard" / "version_0").glob("events.out.tfevents.*"))[-1]
    starts = [e.step for e in EventFileLoader(str(newest)).Load() if e.session_log.status == SessionLog.START]
    assert starts == [5]


@pytest.mark.parametrize("limit", [{"max_epochs": 3}, {"max_steps": 12, "max_epochs": 5}], ids=["epochs", "steps"])
@pytest.mark.parametrize("val", [True, False], ids=["val", "no-val"])
def test_resume_after_a_complete_epoch_starts_the_next_one_exactly(tmp_path, limit, val):
    """Killed in epoch 1: last.ckpt is the end of epoch 0, after its validation. Lightning resumes an
    epoch-end state exactly in both the epoch- and the step-limited modes (its own val-end last.ckpt
    showed epoch 0 again, and an on_train_epoch_end save replays epoch 0 when max_steps is set)."""
    cfg = _config(tmp_path / "b", checkpoint_every_minutes=None, save_top_k=1, **limit)
    with pytest.raises(RuntimeError, match="killed"):
        _fit(cfg, val=val, callbacks=[Kill(6)])
    _next_second()
    seen = SeenAtStart()
    trainer, resumed = _fit(cfg, resume="last", val=val, callbacks=[seen])
    assert (seen.epoch, seen.step) == (1, 4)                # epoch 1 shown, not epoch 0 again
    assert trainer.global_step == 12
    _, full = _fit(_config(tmp_path / "a", checkpoint_every_minutes=None, **limit), val=val)
    a, b = _weights(full), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    if val:   # validation ran once per epoch: epoch 0 (first run), 1 and 2 (resumed)
        assert [s for s, _ in _scalars(tmp_path / "b", "val/dynamic_mean")] == [3, 7, 11]
        assert len(_ckpt_files(tmp_path / "b")) == 2       # last + the best: epoch 0's file stayed in the ranking


def test_resume_of_another_runs_checkpoint_ranks_top_k_in_the_new_folder(tmp_path):
    _fit(_config(tmp_path, run_name="a", max_epochs=1))
    trainer, _ = _fit(_config(tmp_path, run_name="b", max_epochs=2),
                      resume=str(tmp_path / "a" / "checkpoints" / "last.ckpt"))
    best = trainer.checkpoint_callback
    assert best.best_model_score is not None and best.best_model_path.startswith(str(tmp_path / "b"))


CHATTER = ("💡 Tip", "GPU available", "TPU available", "LeafSpec", "smaller than the logging interval",
           "does not have many workers", "exists and is not empty", "was configured so", "Restoring states",
           "Restored all states", "weights_only")


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def _noisy_fit_and_resume(tmp_path):
    """Fewer batches than the logging interval, no loader workers, a resume into a non-empty folder."""
    handler, lg = _Records(), logging.getLogger("lightning.pytorch")
    lg.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            for epochs, resume in ((1, None), (2, "last")):
                cfg = _config(tmp_path, max_epochs=epochs, log_every_n_steps=50)
                train(cfg, None, resume=resume, datamodule=_data(cfg), enable_model_summary=False)
    finally:
        lg.removeHandler(handler)
    return handler.lines + [str(w.message) for w in seen]


def test_lightning_chatter_is_off_during_training_and_restored_after(tmp_path, monkeypatch):
    # Lightning suggests loader workers only where there are cores to spare: pretend there are.
    monkeypatch.setattr("lightning.pytorch.trainer.connectors.data_connector.suggested_max_num_workers", lambda n: 8)
    filters, level = list(warnings.filters), logging.getLogger("lightning.pytorch.utilities.rank_zero").level
    out = _noisy_fit_and_resume(tmp_path / "quiet")
    assert not [line for line in out if any(c in line for c in CHATTER)], out
    assert warnings.filters == filters
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.trainer.connectors.checkpoint_connector"):
        assert not logging.getLogger(name).filters
    assert logging.getLogger("lightning.pytorch.utilities.rank_zero").level == level
    # the same run without the filters says them all: the test sees what it claims to hide
    monkeypatch.setattr("deltaflow.train.run.quiet_lightning", nullcontext)
    out = _noisy_fit_and_resume(tmp_path / "loud")
    for chatter in ("💡 Tip", "GPU available", "smaller than the logging interval", "does not have many workers",
                    "exists and is not empty"):
        assert any(chatter in line for line in out), chatter
