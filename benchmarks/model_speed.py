"""ΔFlow forward latency and peak memory vs number of frames, with active Δ voxels and backbone GFLOP/s.

Input: the reference fixture's real Argoverse 2 pair (P_{t−1}, P_t) and its history frames; for more
than 5 frames, further history frames are made the way the fixture made its own (P_{t−1} seen from
earlier ego poses extrapolated backwards, 7 % dropout, 1 cm jitter; seeded).

    python benchmarks/model_speed.py [--preset deltaflow-av2-leaderboard] [--frames 2 5 10 15] [--repeats 25]
                                     [--load K] [--thread-policy auto|fixed] [--no-contention]
    python benchmarks/model_speed.py --against REV [--rounds 7] [--threads 2 1]

``--against REV``: this build against a worktree of REV in one run (benchmarks/against.py), the builds
alternating round by round: the forward of the preset at every frame count and one training step
(train mode, forward + backward + Adam) of ``deltaflow-cpu-small`` and of the preset at 5 frames, at each
thread count; the ratio new/old of the best rounds with the median of the rounds' own ratios; then the
peak memory of each case in a fresh process per build.

Peak memory: each frame count in a fresh subprocess, so that its peak is its own. Latency: all frame
counts in one process, interleaved round by round (this machine's speed drifts by ±10 % over tens of
seconds, which made ratios of runs made a minute apart swing by ±0.1); the runtime ratio is that of
the best rounds (noise only adds time), with the median of the per-round ratios beside it. Then the
``contention`` section (benchmarks/contention.py): 5 frames alone, beside K CPU-bound processes (default:
one per core) and beside a PyTorch process running small operations, at the default thread count and at
one thread. Prints the tables, the load average beside the figures, and, last, one JSON line.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO.parent / "shared" / "fixtures" / "deltaflow_small_5f" / "input.npz"


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize() / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_frames(num_frames: int, seed: int = 0):
    data = np.load(FIXTURE)
    frames = [data[f"frame{i}"] for i in range(5)]
    poses = [data[f"pose{i}"] for i in range(5)]
    rng = np.random.default_rng(seed)
    p_prev, pose_prev, pose_t = frames[3], poses[3], poses[4]
    step = np.linalg.inv(pose_prev) @ pose_t            # one frame of ego motion
    step_back = np.linalg.inv(step)
    history, hist_poses = frames[:3][::-1], poses[:3][::-1]  # t−2, t−3, t−4
    pose = hist_poses[-1]
    world = p_prev.astype(np.float64) @ pose_prev[:3, :3].T + pose_prev[:3, 3]
    while len(history) < num_frames - 2:
        pose = pose @ step_back
        keep = rng.random(len(world)) > 0.07
        local = (world[keep] - pose[:3, 3]) @ pose[:3, :3]
        history.append((local + rng.normal(0, 0.01, local.shape)).astype(np.float32))
        hist_poses.append(pose)
    history, hist_poses = history[: num_frames - 2][::-1], hist_poses[: num_frames - 2][::-1]
    return history + [frames[3], frames[4]], hist_poses + [poses[3], poses[4]]


def backbone_gflops(conv_pairs) -> float:
    p = conv_pairs.double()
    return float((2 * p[:, 0] * p[:, 1] * p[:, 2]).sum() / 1e9)


def dense_matmul_gflops(n: int = 2048, repeats: int = 5) -> float:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * n**3 / statistics.median(times) / 1e9


def load_case(preset: str, num_frames: int):
    """The preset's model (seeded, so every frame count has the same weights) and its batch."""
    import torch

    import deltaflow
    from deltaflow.models.base import frames_from_numpy

    torch.manual_seed(0)
    model = deltaflow.load(preset, device="cpu", num_frames=num_frames)
    frames, poses = make_frames(num_frames)
    return model, frames_from_numpy(frames, poses, None, num_frames), int(sum(len(f) for f in frames))


def memory_one(preset: str, num_frames: int) -> dict:
    """Peak memory of one frame count, in a fresh process so that the peak is its own."""
    import torch

    model, batch, points = load_case(preset, num_frames)
    base_rss = rss_mb()
    with torch.no_grad():
        for _ in range(2):
            out = model(batch)
    return {
        "num_frames": num_frames,
        "points": points,
        "delta_voxels": int(out.num_delta_voxels),
        "backbone_gflop": backbone_gflops(out.extras["conv_pairs"]),
        "peak_forward_mb": peak_rss_mb() - base_rss,
        "peak_process_mb": peak_rss_mb(),
    }


def time_all(preset: str, frame_counts: list[int], rounds: int) -> dict:
    """Forward and backbone-alone latency of every frame count, interleaved: each round runs every
    frame count once (in rotated order), so a slow spell of the machine hits all of them alike and the
    ratio of a round compares runs made seconds apart."""
    import torch

    from deltaflow.ops.sparse_tensor import SparseTensor
    from deltaflow.ops.voxelize import coords_from_keys

    cases = {n: load_case(preset, n) for n in frame_counts}
    forward = {n: [] for n in frame_counts}
    backbone = {n: [] for n in frame_counts}
    with torch.no_grad():
        outs = {}
        for _ in range(2):  # warm-up (model(batch) runs under the thread policy; model.backbone does not)
            for n, (model, batch, _) in cases.items():
                outs[n] = model(batch)
        for r in range(rounds):
            order = frame_counts[r % len(frame_counts):] + frame_counts[: r % len(frame_counts)]
            for n in order:
                model, batch, _ = cases[n]
                t = time.perf_counter()
                model(batch)
                forward[n].append(time.perf_counter() - t)
                grid = model.config.grid_size
                x = SparseTensor(outs[n].extras["delta_features"], coords_from_keys(outs[n].extras["delta_keys"], grid),
                                 grid, 1)
                t = time.perf_counter()
                model.backbone(x)
                backbone[n].append(time.perf_counter() - t)
    return {"forward": forward, "backbone": backbone, "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="deltaflow-av2-leaderboard")
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 5, 10, 15])
    ap.add_argument("--repeats", type=int, default=25, help="interleaved rounds (each runs every frame count once)")
    ap.add_argument("--load", type=int, default=None, help="CPU-bound neighbours of the contention section (default: cores)")
    ap.add_argument("--thread-policy", choices=("auto", "fixed"), default="auto", help="deltaflow's thread policy")
    ap.add_argument("--no-contention", action="store_true", help="skip the contention section")
    ap.add_argument("--_memory", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--against", metavar="REV", help="time this build against a worktree of REV (interleaved)")
    ap.add_argument("--rounds", type=int, default=7, help="--against: interleaved rounds per case")
    ap.add_argument("--threads", type=int, nargs="+", default=None,
                    help="--against: thread counts (default: torch's default, then 1)")
    args = ap.parse_args()
    if args.against:
        if not FIXTURE.exists():
            sys.exit(f"{FIXTURE} not found: this benchmark needs ../shared beside the repository")
        against_main(args)
        return
    from deltaflow.ops.threads import set_thread_policy

    set_thread_policy(args.thread_policy)
    if not FIXTURE.exists():
        sys.exit(f"{FIXTURE} not found: this benchmark needs ../shared beside the repository")
    if args._memory:
        print(json.dumps(memory_one(args.preset, args._memory)))
        return
    if 2 not in args.frames:
        args.frames = [2] + args.frames
    rows = []
    for n in args.frames:
        res = subprocess.run([sys.executable, __file__, "--preset", args.preset, "--_memory", str(n)],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    import os

    print(f"load average before timing: {os.getloadavg()[0]:.2f} (1 min), thread policy {args.thread_policy}")
    timing = time_all(args.preset, args.frames, args.repeats)
    roof = dense_matmul_gflops()
    t2 = timing["forward"][2]
    print(f"preset {args.preset}, {timing['threads']} threads, {args.repeats} interleaved rounds after 2 warm-up "
          f"rounds; latency = median (best) over rounds; t/t2 = ratio of the best rounds, and the median of the "
          f"rounds' own ratios (min–max)")
    print(f"{'frames':>6} {'points':>9} {'Δ voxels':>9} {'latency s':>15} {'peak MB':>8} {'t/t2':>6} {'median':>7} "
          f"{'min–max':>10} {'vox/vox2':>8} {'target':>7} {'backbone s':>10} {'GFLOP/s':>8}")
    base = next(r for r in rows if r["num_frames"] == 2)
    for r in rows:
        n = r["num_frames"]
        ratios = [a / b for a, b in zip(timing["forward"][n], t2)]
        r["latency_s"] = statistics.median(timing["forward"][n])
        r["latency_best_s"] = min(timing["forward"][n])
        r["backbone_s"] = statistics.median(timing["backbone"][n])
        r["threads"] = timing["threads"]
        # Noise on this machine only ever adds time, so the best rounds are the truest estimate of each
        # cost (timeit's reasoning); the median of the per-round ratios is printed beside it.
        r["runtime_ratio"] = r["latency_best_s"] / min(t2)
        r["runtime_ratio_median"] = statistics.median(ratios)
        r["runtime_ratio_range"] = [min(ratios), max(ratios)]
        r["voxel_ratio"] = r["delta_voxels"] / base["delta_voxels"]
        r["ratio_target"] = 1.15 * r["voxel_ratio"]
        r["meets_scaling_target"] = r["runtime_ratio"] <= r["ratio_target"]
        r["backbone_gflops_per_s"] = r["backbone_gflop"] / r["backbone_s"]
        print(f"{n:>6} {r['points']:>9} {r['delta_voxels']:>9} {r['latency_s']:>7.3f} ({r['latency_best_s']:.3f}) "
              f"{r['peak_forward_mb']:>8.0f} {r['runtime_ratio']:>6.2f} {r['runtime_ratio_median']:>7.2f} "
              f"{min(ratios):>4.2f}–{max(ratios):<4.2f} {r['voxel_ratio']:>9.2f} "
              f"{'ok' if r['meets_scaling_target'] else 'MISS':>7} {r['backbone_s']:>10.3f} "
              f"{r['backbone_gflops_per_s']:>8.1f}")
    print(f"target: t/t2 ≤ 1.15 × vox/vox2; dense float32 matmul roof on this machine: {roof:.1f} GFLOP/s")
    five = next((r for r in rows if r["num_frames"] == 5), None)
    if five:
        print(f"5 frames: {five['latency_s']:.3f} s (target ≤ 0.6 s), peak forward memory "
              f"{five['peak_forward_mb']:.0f} MB (target ≤ 600 MB)")
    contention = None
    if not args.no_contention:
        from contention import print_table, run_contention

        contention = run_contention(args.load, policy=args.thread_policy, preset=args.preset)
        print_table(contention)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(json.dumps({"preset": args.preset, "dense_matmul_gflops_per_s": roof, "rows": rows,
                      "contention": contention}))


def against_main(args) -> None:
    import os

    import torch

    from against import Builds, ratio

    threads = args.threads or sorted({torch.get_num_threads(), 1}, reverse=True)
    cases = [("forward", args.preset, n) for n in args.frames]
    cases += [("train", "deltaflow-cpu-small", 5), ("train", args.preset, 5)]
    results = {"against": args.against, "threads": {}, "memory": {}}
    with Builds(args.against) as builds:
        print(f"new = this tree, old = {args.against} ({builds.sha}); {args.rounds} interleaved rounds per case "
              f"after 2 warm-up runs; ratio new/old of the best rounds, median of the rounds' ratios (min–max)")
        for t in threads:
            before = os.getloadavg()[0]
            times = builds.interleaved(cases, threads=t, rounds=args.rounds)
            after = os.getloadavg()[0]
            print(f"\n{t} thread(s), load average {before:.2f} → {after:.2f}")
            print(f"{'case':<44} {'old s':>8} {'new s':>8} {'new/old':>8} {'median':>7} {'min–max':>11}")
            rows = []
            for case in cases:
                r = ratio(times[tuple(case)])
                r.update({"case": list(case), "load_average": [before, after]})
                rows.append(r)
                print(f"{' '.join(map(str, case)):<44} {r['old_best_s']:>8.3f} {r['new_best_s']:>8.3f} "
                      f"{r['ratio_best']:>8.2f} {r['ratio_median']:>7.2f} "
                      f"{r['ratio_range'][0]:>5.2f}–{r['ratio_range'][1]:<5.2f}")
            results["threads"][t] = rows
        print(f"\npeak memory (MB, whole process, fresh process per build and case, {threads[0]} thread(s)); "
              f"'over the loaded': the case's own peak above the process with its model (and compiled kernels) loaded")
        for case in [("forward", args.preset, 5), ("train", "deltaflow-cpu-small", 5), ("train", args.preset, 5)]:
            mem = builds.peak_memory_mb(case, threads[0])
            results["memory"][" ".join(map(str, case))] = mem
            print(f"{' '.join(map(str, case)):<44} old {mem['old']['peak_mb']:>7.0f}  new {mem['new']['peak_mb']:>7.0f}"
                  f"  (over the loaded model: {mem['old']['peak_over_loaded_mb']:.0f} → "
                  f"{mem['new']['peak_over_loaded_mb']:.0f})")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
