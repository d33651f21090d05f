"""Training progress counts the steps that will run: log lines off a terminal, from a resumed step."""
from __future__ import annotations

import io
import itertools

import lightning as L
import torch

from deltaflow.train.progress import StepProgress, _duration


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Linear(2, 1)

    def training_step(self, batch, _):
        loss = self.w(batch).pow(2).mean()
        self.log("train/loss", loss)
        return loss

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0)   # a constant loss: the printed value is known

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.ones(10, 2), batch_size=2)   # 5 batches per epoch


def _fit(progress, **kw):
    torch.manual_seed(0)
    trainer = L.Trainer(callbacks=[progress], logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", **kw)
    trainer.fit(_Tiny())


def test_log_lines_every_n_steps_and_at_the_last_step():
    out = io.StringIO()
    ticks = itertools.count(0.0, 0.5)   # 0.5 s per call of the clock
    _fit(StepProgress(every_n=3, stream=out, clock=lambda: next(ticks)), max_steps=7)
    lines = out.getvalue().splitlines()
    assert [line.split(",")[0] for line in lines] == ["train: step 3/7 (43 %)", "train: step 6/7 (86 %)",
                                                      "train: step 7/7 (100 %)"]
    assert all("s/step" in line and "loss " in line for line in lines)
    assert "left" in lines[0] and "left" not in lines[-1]   # the last line: nothing left
    assert "0.17 s/step" in lines[0]   # the clock is read at the start and at each line: 0.5 s over 3 steps


def test_epochs_without_max_steps_count_epochs_times_batches():
    out = io.StringIO()
    _fit(StepProgress(every_n=5, stream=out), max_epochs=3)
    assert [line.split(",")[0] for line in out.getvalue().splitlines()] == [
        "train: step 5/15 (33 %)", "train: step 10/15 (67 %)", "train: step 15/15 (100 %)"]


def test_durations_read_naturally():
    assert _duration(42) == "42 s" and _duration(600) == "10 min" and _duration(3 * 3600 + 300) == "3h05m"
