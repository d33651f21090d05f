"""Training progress in optimiser steps: a bar on a terminal, a log line every N steps elsewhere.

Lightning's bar counts batches per epoch (``Epoch 7/9 54/78``) whatever ``max_steps`` says, so a run that
stops at step 600 ends the bar mid-epoch; and redirected to a file or a pipe it prints nothing useful.
This one counts the steps that will run (``max_steps``, else epochs × batches), from the resumed step,
with the loss, the seconds per step and the time left.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

import lightning as L


def planned_steps(trainer: L.Trainer) -> int | None:
    """The optimiser steps this run ends at: ``max_steps``, else epochs × batches per epoch (None: unknown)."""
    if trainer.max_steps and trainer.max_steps > 0:
        return int(trainer.max_steps)
    batches = trainer.num_training_batches
    if trainer.max_epochs is None or trainer.max_epochs < 0 or not isinstance(batches, int):
        return None
    return int(trainer.max_epochs * batches // max(1, trainer.accumulate_grad_batches))


def _duration(seconds: float) -> str:
    m = int(round(seconds / 60))
    return f"{m // 60}h{m % 60:02d}m" if m >= 60 else f"{max(seconds, 0):.0f} s" if seconds < 90 else f"{m} min"


class StepProgress(L.Callback):
    """``every_n``: steps between log lines when ``stream`` is not a terminal (or ``bar`` is False)."""

    def __init__(self, every_n: int = 50, bar: bool | None = None, stream: TextIO | None = None,
                 clock: Callable[[], float] = time.perf_counter):
        self.every_n, self.stream, self.clock = max(1, int(every_n)), stream, clock
        self._bar_wanted = bar
        self.bar = None

    def _out(self) -> TextIO:
        return self.stream or sys.stdout

    def on_train_start(self, trainer, pl_module) -> None:
        self.total, self.first = planned_steps(trainer), int(trainer.global_step)
        self.t0 = self.clock()
        tty = bool(getattr(self._out(), "isatty", lambda: False)())
        if (self._bar_wanted if self._bar_wanted is not None else tty) and trainer.is_global_zero:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, initial=self.first, desc="train", unit="step", file=self._out(),
                            dynamic_ncols=True)
        elif trainer.is_global_zero and self.first:
            print(f"train: resuming at step {self.first}" + (f" of {self.total}" if self.total else ""),
                  file=self._out(), flush=True)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if not trainer.is_global_zero:
            return
        step = int(trainer.global_step)
        loss = trainer.callback_metrics.get("train/loss")
        loss_text = "" if loss is None else f"loss {float(loss):.4f}"
        if self.bar is not None:
            self.bar.update(step - self.bar.n)
            if loss_text:
                self.bar.set_postfix_str(loss_text, refresh=False)
            return
        if step % self.every_n and step != self.total:
            return
        done = step - self.first
        per = (self.clock() - self.t0) / done if done > 0 else float("nan")
        parts = [f"train: step {step}" + (f"/{self.total} ({100 * step / self.total:.0f} %)" if self.total else "")]
        if loss_text:
            parts.append(loss_text)
        if done > 0:
            parts.append(f"{per:.2f} s/step")
            if self.total and step < self.total:
                parts.append(f"{_duration(per * (self.total - step))} left")
        print(", ".join(parts), file=self._out(), flush=True)

    def on_train_end(self, trainer, pl_module) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
