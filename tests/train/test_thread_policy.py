"""The thread policy covers whole training steps: forward, backward and the optimiser run on the count
read once when the batch starts; torch's own count is back when it ends."""
from __future__ import annotations

import lightning as L
import torch

from deltaflow.ops import threads
from deltaflow.train.thread_policy import ThreadPolicyCallback
from tests.train.test_lightning import _config, _fit


class RecordThreads(L.Callback):
    """Torch's thread count in backward and at the optimiser step, per batch."""

    def __init__(self):
        self.seen = []

    def on_after_backward(self, trainer, pl_module):
        self.seen.append(("backward", torch.get_num_threads()))

    def on_before_optimizer_step(self, trainer, pl_module, optimizer):
        self.seen.append(("optimiser", torch.get_num_threads()))


def test_backward_and_optimiser_run_on_the_free_cores(tmp_path, monkeypatch):
    looks = []
    monkeypatch.setattr(threads, "_usable_cores", lambda: 2)
    monkeypatch.setattr(threads, "runnable_elsewhere", lambda: looks.append(1) or 1)   # one core busy elsewhere
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        record = RecordThreads()
        trainer, _ = _fit(_config(tmp_path, max_epochs=1), val=False, callbacks=[record])
        assert any(isinstance(c, ThreadPolicyCallback) for c in trainer.callbacks)
        assert trainer.global_step == 4 and len(record.seen) == 8
        assert all(n == 1 for _, n in record.seen)
        assert len(looks) == 4                      # one look per step: its forward keeps the step's count
        assert torch.get_num_threads() == 2         # restored after the last step
    finally:
        torch.set_num_threads(before)


def test_a_forward_inside_a_step_keeps_the_steps_count(monkeypatch):
    monkeypatch.setattr(threads, "_usable_cores", lambda: 4)
    before = torch.get_num_threads()
    torch.set_num_threads(4)
    try:
        monkeypatch.setattr(threads, "runnable_elsewhere", lambda: 1)
        with threads.step_threads() as n:
            assert n == 3 and torch.get_num_threads() == 3
            monkeypatch.setattr(threads, "runnable_elsewhere", lambda: 3)   # a look now would say 1
            with threads.forward_threads() as inner:
                assert inner == 3 and torch.get_num_threads() == 3
        assert torch.get_num_threads() == 4
        with threads.forward_threads() as alone:                            # outside a step: looks again
            assert alone == 1
    finally:
        torch.set_num_threads(before)
