"""ΔFlow latency on a busy CPU: alone, beside K CPU-bound processes, and beside one other PyTorch process
running small operations — at torch's default thread count and at one thread, under the thread policy
(deltaflow/ops/threads.py; ``--thread-policy fixed`` measures torch's plain behaviour).

    python benchmarks/contention.py [--load K] [--repeats 5] [--thread-policy auto|fixed] [--train]

The neighbours are started and stopped here and stop by themselves after ``--max-seconds``. Each
condition times ``model.predict`` (the public path) on the real AV2 pair + history at 5 frames of the
leaderboard preset; latency = median of the repeats after one warm-up, the two thread counts
interleaved round by round. ``model_speed.py`` prints the
same table as its ``contention`` section. ``--train`` times one training step instead (train mode on the
same frames: forward, loss, backward, Adam; ``deltaflow-cpu-small``, 5 frames, under the thread policy as
the trainer runs it; benchmarks/step_cases.py).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

TARGET_SLOWDOWN = 3.0   # a fair share of 2 cores is 2×


def _cpu_bound(stop, deadline: float) -> None:
    x = 0
    while not stop.is_set() and time.time() < deadline:
        for i in range(20000):
            x += i * i


def _torch_small_ops(stop, deadline: float) -> None:
    """Another PyTorch process at its default thread count, as a data worker or a second model runs."""
    import torch

    g = torch.Generator().manual_seed(0)
    feats, w = torch.randn(20000, 32, generator=g), torch.randn(32, 32, generator=g)
    idx = torch.randint(0, 20000, (20000,), generator=g)
    out = torch.zeros(20000, 32)
    while not stop.is_set() and time.time() < deadline:
        out.index_add_(0, idx, feats.index_select(0, idx) @ w)


class Neighbours:
    """K processes of one kind, bounded in time, stopped on exit."""

    def __init__(self, kind: str, count: int, max_seconds: float):
        self.kind, self.count, self.max_seconds = kind, count, max_seconds

    def __enter__(self):
        ctx = mp.get_context("spawn")
        self.stop = ctx.Event()
        target = _cpu_bound if self.kind == "cpu" else _torch_small_ops
        deadline = time.time() + self.max_seconds
        self.procs = [ctx.Process(target=target, args=(self.stop, deadline), daemon=True) for _ in range(self.count)]
        for p in self.procs:
            p.start()
        time.sleep(1.0 if self.kind == "torch" else 0.3)   # let them get going (torch import)
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()


def _latencies(run, thread_counts, repeats: int) -> dict[int, float]:
    """Median predict time per thread count, the counts interleaved round by round (in alternating
    order), so that a slow spell of the machine or of a neighbour hits both alike."""
    import torch

    before = torch.get_num_threads()
    times: dict[int, list[float]] = {t: [] for t in thread_counts}
    try:
        for t in thread_counts:   # warm-up
            torch.set_num_threads(t)
            run()
        for r in range(repeats):
            for t in (thread_counts if r % 2 == 0 else thread_counts[::-1]):
                torch.set_num_threads(t)
                start = time.perf_counter()
                run()
                times[t].append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(before)
    return {t: statistics.median(v) for t, v in times.items()}


def run_contention(load: int | None = None, repeats: int = 8, policy: str = "auto", max_seconds: float = 240.0,
                   preset: str | None = None, train: bool = False) -> dict:
    import torch

    import deltaflow
    from model_speed import make_frames

    try:
        from deltaflow.ops.threads import set_thread_policy
    except ImportError:   # a deltaflow from before the thread policy (to measure "before" on one machine)
        policy = "none (deltaflow without a thread policy)"
    else:
        set_thread_policy(policy)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = cores if load is None else load
    default_threads = torch.get_num_threads()
    if train:
        from step_cases import build_case

        preset = preset or "deltaflow-cpu-small"
        run = build_case("train", preset, 5)
    else:
        preset = preset or "deltaflow-av2-leaderboard"
        torch.manual_seed(0)
        model = deltaflow.load(preset, device="cpu")
        frames, poses = make_frames(5)

        def run():
            model.predict(frames, poses)
    conditions = [("alone", None, 0), (f"{load} CPU-bound", "cpu", load), ("1 PyTorch small-ops", "torch", 1)]
    rows = []
    for name, kind, count in conditions:
        row = {"condition": name, "load_average_before": os.getloadavg()[0]}
        counts = (default_threads, 1) if default_threads > 1 else (1,)
        if kind is None:
            lat = _latencies(run, counts, repeats)
        else:
            with Neighbours(kind, count, max_seconds):
                lat = _latencies(run, counts, repeats)
        row.update({f"t{t}": v for t, v in lat.items()})
        row["load_average_after"] = os.getloadavg()[0]
        rows.append(row)
    alone = rows[0]
    for row in rows:
        row["slowdown_default"] = row[f"t{default_threads}"] / alone[f"t{default_threads}"]
        row["slowdown_1"] = row["t1"] / alone["t1"]
        row["default_not_slower_than_1"] = row[f"t{default_threads}"] <= row["t1"] * 1.05   # 5 % timing noise
        row["meets_target"] = (row["slowdown_default"] <= TARGET_SLOWDOWN) and row["default_not_slower_than_1"]
    return {"preset": preset, "frames": 5, "what": "training step" if train else "predict", "policy": policy, "cores": cores, "default_threads": default_threads,
            "repeats": repeats, "rows": rows}


def print_table(res: dict) -> None:
    d = res["default_threads"]
    what = res.get("what", "predict")
    print(f"contention: {res['preset']}, 5 frames, {what}, thread policy {res['policy']}, {res['cores']} cores, "
          f"median of {res['repeats']} runs per cell (load average before → after each condition)")
    print(f"{'condition':<22} {f'{d} threads s':>12} {'1 thread s':>11} {f'slowdown@{d}':>12} {'slowdown@1':>11} "
          f"{'target':>7} {'load avg':>12}")
    for r in res["rows"]:
        ok = "–" if r["condition"] == "alone" else ("ok" if r["meets_target"] else "MISS")
        print(f"{r['condition']:<22} {r[f't{d}']:>12.3f} {r['t1']:>11.3f} {r['slowdown_default']:>12.2f} "
              f"{r['slowdown_1']:>11.2f} {ok:>7} {r['load_average_before']:>5.2f} → {r['load_average_after']:<5.2f}")
    print(f"target: slowdown at {d} threads ≤ {TARGET_SLOWDOWN:g}× beside {res['cores']} CPU-bound processes and "
          f"beside a PyTorch neighbour, and {d} threads never slower than 1 thread")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--load", type=int, default=None, help="CPU-bound neighbours (default: the number of cores)")
    ap.add_argument("--repeats", type=int, default=8, help="timed predicts per cell (median), thread counts interleaved")
    ap.add_argument("--thread-policy", choices=("auto", "fixed"), default="auto", help="deltaflow's thread policy")
    ap.add_argument("--max-seconds", type=float, default=240.0, help="each neighbour stops by itself after this")
    ap.add_argument("--train", action="store_true", help="time a training step (deltaflow-cpu-small) instead of predict")
    ap.add_argument("--preset", default=None, help="default: deltaflow-av2-leaderboard (predict), deltaflow-cpu-small (--train)")
    args = ap.parse_args()
    res = run_contention(args.load, args.repeats, args.thread_policy, args.max_seconds, args.preset, args.train)
    print_table(res)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
