"""What the speed benchmarks time, written against the API that old and new builds share (so that
``--against REV`` times the same thing on a worktree of REV): an eval forward of a preset at N frames, and
one training step (train mode: forward, a loss, backward, Adam) on the real AV2 frame of the reference
fixture, under the thread policy as the trainer runs it where the build has one for whole steps."""
from __future__ import annotations

import contextlib
import resource

from model_speed import make_frames


def _policy_over_step():
    try:
        from deltaflow.ops.threads import step_threads
    except ImportError:   # a build from before the step policy: its forward alone is under the policy
        return contextlib.nullcontext
    return step_threads


def build_case(kind: str, preset: str, num_frames: int):
    """A callable that runs the case once (its weights seeded, the same for every build)."""
    import torch

    import deltaflow
    from deltaflow.models.base import frames_from_numpy

    torch.manual_seed(0)
    model = deltaflow.load(preset, device="cpu", num_frames=num_frames)
    frames, poses = make_frames(num_frames)
    batch = frames_from_numpy(frames, poses, None, num_frames)
    if kind == "forward":
        model.eval()

        def run():
            with torch.no_grad():
                model(batch)
        return run
    if kind != "train":
        raise ValueError(f"unknown case kind {kind!r}")
    model.train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    policy = _policy_over_step()

    def run():
        with policy():
            out = model(batch)
            loss = out.flow_total.square().sum(dim=1).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
    return run


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
