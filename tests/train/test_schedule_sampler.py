"""LR schedule values by hand; sampler sharding, seeding and resume position."""
import math

import pytest
import torch

from deltaflow.train.sampler import EpochIndexedDataset, ShardedEpochSampler
from deltaflow.train.schedule import build_scheduler, lr_at_step


def test_warmup_then_cosine_to_min_lr():
    # 11 steps, 2 warm-up steps: 0.5, 1.0, then cosine over steps 2..10 (t = (step − 2) / 8)
    lrs = [lr_at_step(s, 11, 2, 1.0, 0.1, "cosine") for s in range(11)]
    assert lrs[0] == pytest.approx(0.5) and lrs[1] == pytest.approx(1.0)
    assert lrs[2] == pytest.approx(1.0)
    assert lrs[6] == pytest.approx(0.1 + 0.9 * 0.5)          # t = 0.5
    assert lrs[10] == pytest.approx(0.1)                     # last step ends at min_lr
    assert lrs[4] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4)))
    assert lr_at_step(7, 11, 2, 4e-3, 0.0, "constant") == 4e-3


def test_step_schedule_halves_every_step_size():
    # TeFlow's StepLR(step_size=9 epochs, gamma=0.5) at 3 steps per epoch: 27 steps per stage
    lrs = [lr_at_step(s, 45 * 3, 0, 2e-3, 0.0, "step", step_size=27, gamma=0.5) for s in (0, 26, 27, 53, 54)]
    assert lrs == pytest.approx([2e-3, 2e-3, 1e-3, 1e-3, 5e-4])
    with pytest.raises(ValueError, match="step_size"):
        lr_at_step(0, 10, 0, 1.0, 0.0, "step")


def test_scheduler_drives_the_optimizer():
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=2e-3)
    sched = build_scheduler(opt, total_steps=5, warmup_steps=1, lr=2e-3, min_lr=2e-4, schedule="cosine")
    seen = []
    for _ in range(5):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen[0] == pytest.approx(2e-3) and seen[-1] == pytest.approx(2e-4)
    with pytest.raises(ValueError, match="schedule"):
        lr_at_step(0, 5, 1, 1.0, 0.1, "linear")


def test_sampler_shards_are_disjoint_equal_and_seeded():
    a = ShardedEpochSampler(11, batch_size=2, seed=3, rank=0, world_size=2)
    b = ShardedEpochSampler(11, batch_size=2, seed=3, rank=1, world_size=2)
    ia, ib = list(a), list(b)
    assert len(ia) == len(ib) == 4 == len(a)               # 11 // (2·2) · 2 per rank
    assert not set(ia) & set(ib)
    assert list(ShardedEpochSampler(11, 2, seed=3, rank=0, world_size=2)) == ia
    a.set_epoch(1)
    assert list(a) != ia and sorted(set(list(a))) != []
    val = [list(ShardedEpochSampler(5, 2, shuffle=False, drop_last=False, rank=r, world_size=2)) for r in (0, 1)]
    assert val == [[0, 2, 4], [1, 3]]                        # every frame exactly once


def test_sampler_resume_skips_the_trained_batches():
    full = list(ShardedEpochSampler(12, 2, seed=1))
    s = ShardedEpochSampler(12, 2, seed=1)
    s.resume(epoch=0, batches_done=2)
    assert list(s) == full[4:]
    assert list(s) == full                                   # only the resumed pass skips
    s.resume(epoch=0, batches_done=6)                        # finished epoch → the next one from its start
    nxt = ShardedEpochSampler(12, 2, seed=1)
    nxt.set_epoch(1)
    assert s.epoch == 1 and list(s) == list(nxt)


def test_epoch_is_encoded_in_the_keys():
    class Recorder:
        def __init__(self):
            self.epoch = None

        def set_epoch(self, e):
            self.epoch = e

        def __len__(self):
            return 4

        def __getitem__(self, i):
            return (self.epoch, i)

    s = ShardedEpochSampler(4, 2, shuffle=False, encode_epoch=True)
    s.set_epoch(3)
    ds = EpochIndexedDataset(Recorder())
    assert [ds[k] for k in s] == [(3, 0), (3, 1), (3, 2), (3, 3)]
