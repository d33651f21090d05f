"""How many CPU threads a forward pass uses: the thread policy.

A forward pass of these sparse networks is thousands of small parallel regions (gathers, small GEMMs,
scatter-adds), each ending in a barrier that waits for every intra-op thread. When other processes hold
the cores (data-loader workers, a second model, a shared server) the barrier waits for the scheduler to
run a descheduled thread, and a 0.4 s forward became 1.3–45 s, slower than the same forward on one
thread. So, by default (policy ``"auto"``), each forward counts the cores that other processes are using
right now (the kernel's count of runnable tasks, less this process's own, the least of three looks 1 ms
apart) and runs on at most the cores
that are free, never fewer than one, never more than ``torch.get_num_threads()``; torch's setting is
restored when the forward ends. Results do not depend on the thread count (every reduction here is
ordered; tests check it bit for bit). ``"fixed"`` leaves torch's thread count alone.

Training steps run under the same policy as a whole (``step_threads``, entered by the trainer's
``ThreadPolicyCallback`` for every batch): the forward, the loss, backward and the optimiser step all run
on the count read once at the start of the step — backward alone is more parallel regions than the
forward, and without the policy a step beside one other PyTorch process took 13–30× its time alone.
A forward inside a step keeps the step's count (no second look at the load).

The policy is the explicit knob ``deltaflow.ops.threads.set_thread_policy`` (or the ``thread_policy``
context manager); nothing is changed at import.
"""
from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import torch

ThreadPolicy = Literal["auto", "fixed"]
THREAD_POLICIES: tuple[str, ...] = ("auto", "fixed")

_policy: ThreadPolicy = "auto"
_state = threading.local()   # .depth: policy blocks this thread is inside (a forward inside a step)
# How the load is read at the start of a forward (see runnable_elsewhere): about 2 ms when busy, less idle.
SAMPLES = 3
SAMPLE_GAP_S = 0.001


def set_thread_policy(policy: ThreadPolicy) -> None:
    """``"auto"`` (default): each forward uses the free cores only; ``"fixed"``: torch's thread count as set."""
    global _policy
    if policy not in THREAD_POLICIES:
        raise ValueError(f"thread policy must be one of {THREAD_POLICIES}, got {policy!r}")
    _policy = policy


def get_thread_policy() -> ThreadPolicy:
    return _policy


@contextlib.contextmanager
def thread_policy(policy: ThreadPolicy) -> Iterator[None]:
    """Run a block under ``policy``, then restore the previous one."""
    previous = get_thread_policy()
    set_thread_policy(policy)
    try:
        yield
    finally:
        set_thread_policy(previous)


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _runnable_now() -> int | None:
    """Tasks of other processes running or waiting for a core at this instant (None where the kernel does
    not tell: not Linux). ``procs_running`` of /proc/stat counts every runnable task, ours included."""
    try:
        text = Path("/proc/stat").read_text()
    except OSError:
        return None
    total = next((int(line.split()[1]) for line in text.splitlines() if line.startswith("procs_running")), None)
    if total is None:
        return None
    ours = 0
    for task in Path("/proc/self/task").iterdir():
        try:
            # state is the field after the parenthesised name, which may itself hold spaces
            ours += (task / "stat").read_text().rsplit(")", 1)[1].split()[0] == "R"
        except (OSError, IndexError):
            continue
    return max(0, total - max(ours, 1))


def runnable_elsewhere(samples: int = SAMPLES, gap_s: float = SAMPLE_GAP_S) -> int | None:
    """Cores that other processes keep busy: the fewest runnable tasks of theirs over ``samples`` looks
    ``gap_s`` apart. A process that computes is runnable at every look; a kernel worker or a short task
    that happens to run at one look is not counted (measured here: an idle machine read as busy once in
    300 tries with 3 looks 1 ms apart, 2 in 100 with one look)."""
    counts = []
    for i in range(samples):
        n = _runnable_now()
        if n is None:
            return None
        counts.append(n)
        if n == 0:
            break
        if i + 1 < samples:
            time.sleep(gap_s)
    return min(counts)


def threads_for_forward() -> int:
    """Threads the next forward should use under the current policy."""
    requested = torch.get_num_threads()
    if _policy == "fixed" or requested <= 1:
        return requested
    others = runnable_elsewhere()
    if others is None:
        return requested
    return max(1, min(requested, _usable_cores() - others))


@contextlib.contextmanager
def forward_threads() -> Iterator[int]:
    """The thread count of one forward (or one training step) under the policy; torch's own setting is
    restored afterwards. Inside another such block the outer block's count is kept."""
    requested = torch.get_num_threads()
    depth = getattr(_state, "depth", 0)
    n = requested if depth else threads_for_forward()
    _state.depth = depth + 1
    try:
        if n == requested:
            yield n
            return
        torch.set_num_threads(n)
        try:
            yield n
        finally:
            torch.set_num_threads(requested)
    finally:
        _state.depth = depth


# A training step (forward, loss, backward, optimiser) under the policy: the same rule as a forward.
step_threads = forward_threads


def describe_thread_policy() -> str:
    """One line for ``deltaflow info``."""
    requested = torch.get_num_threads()
    if _policy == "fixed":
        return f"fixed: {requested} thread(s) per forward (torch.get_num_threads())"
    others = runnable_elsewhere()
    now = "" if others is None else f"; now {threads_for_forward()} ({others} task(s) of other processes running)"
    return (f"auto: up to {requested} thread(s) per forward, only on cores that other processes leave free"
            f"{now}")
