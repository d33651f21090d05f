"""The thread policy (deltaflow/ops/threads.py) over whole training steps: a Lightning callback that
enters ``step_threads`` when a batch starts and leaves it when the batch ends, so that the forward, the
loss, backward, gradient clipping and the optimiser step all run on the cores other processes leave free."""
from __future__ import annotations

import lightning as L

from deltaflow.ops.threads import step_threads


class ThreadPolicyCallback(L.Callback):
    def __init__(self):
        self._step = None

    def _enter(self, trainer) -> None:
        self._leave()
        if trainer.strategy.root_device.type == "cpu":
            self._step = step_threads()
            self._step.__enter__()

    def _leave(self) -> None:
        if self._step is not None:
            step, self._step = self._step, None
            step.__exit__(None, None, None)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._enter(trainer)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._leave()

    def on_exception(self, trainer, pl_module, exception) -> None:
        self._leave()

    def on_train_end(self, trainer, pl_module) -> None:
        self._leave()
