"""Learning-rate schedules (SPEC §4): linear warm-up + cosine to ``min_lr``, a constant rate, or steps
(× gamma every ``step_size`` steps, the TeFlow reference's StepLR)."""
from __future__ import annotations

import math

import torch


def lr_at_step(step: int, total_steps: int, warmup_steps: int, lr: float, min_lr: float, schedule: str,
               step_size: int = 0, gamma: float = 1.0) -> float:
    """Learning rate used by optimiser step ``step`` (0-based).

    cosine: lr·(step+1)/warmup during warm-up, then min_lr + (lr − min_lr)·½(1 + cos(π·t)) with t going
    from 0 (end of warm-up) to 1 (last step); constant: lr; step: lr·gamma^⌊step / step_size⌋.
    """
    if schedule == "constant":
        return lr
    if schedule == "step":
        if step_size < 1:
            raise ValueError(f"the step lr schedule needs step_size ≥ 1, got {step_size}")
        return lr * gamma ** (step // step_size)
    if schedule != "cosine":
        raise ValueError(f"unknown lr schedule {schedule!r}; use 'cosine', 'constant' or 'step'")
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    span = max(1, total_steps - 1 - warmup_steps)
    t = min(1.0, (step - warmup_steps) / span)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * t))


def build_scheduler(optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int, lr: float,
                    min_lr: float, schedule: str, step_size: int = 0,
                    gamma: float = 1.0) -> torch.optim.lr_scheduler.LambdaLR:
    """A per-step LambdaLR (the optimiser's base lr must be ``lr``)."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_at_step(step, total_steps, warmup_steps, lr, min_lr, schedule, step_size,
                                           gamma) / lr
    )
