"""FlowStream per-frame latency and memory over a long stream: it must stay flat.

A 200-scan stream is made from the real AV2 pair of the reference fixture (P_{t−1} seen from ego poses
swinging 10 frames forward and back, 7 % dropout and 1 cm jitter per scan, seeded), pushed
one scan at a time through ``deltaflow.FlowStream`` on the leaderboard preset (5 frames). Prints p50,
p95 and max latency after warm-up, p95 / p50 (target ≤ 1.3), and the resident memory after the warm-up
and at the end (target: no growth beyond noise), with the load average beside the figures.

    python benchmarks/stream_speed.py [--scans 200] [--warmup 10] [--preset deltaflow-av2-leaderboard]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import FIXTURE, rss_mb  # noqa: E402


def make_stream(num_scans: int, seed: int = 0, swing: int = 10):
    """Scans of a static world (the real P_{t−1} in world coordinates) seen from an ego that moves with the
    fixture's own per-frame motion, ``swing`` frames forward and back again, so that every scan sees about
    as much of the world (a latency that changes over the stream would then be the stream's, not the
    content's)."""
    data = np.load(FIXTURE)
    p_prev, pose_prev, pose_t = data["frame3"], data["pose3"], data["pose4"]
    step = np.linalg.inv(pose_prev) @ pose_t
    world = p_prev.astype(np.float64) @ pose_prev[:3, :3].T + pose_prev[:3, 3]
    rng = np.random.default_rng(seed)
    for i in range(num_scans):
        k = i % (2 * swing)
        pose = pose_prev @ np.linalg.matrix_power(step, k if k <= swing else 2 * swing - k)
        keep = rng.random(len(world)) > 0.07
        local = (world[keep] - pose[:3, 3]) @ pose[:3, :3]
        yield (local + rng.normal(0, 0.01, local.shape)).astype(np.float32), pose, 100_000_000 * i


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=200, help="scans pushed")
    ap.add_argument("--warmup", type=int, default=10, help="results left out of the figures")
    ap.add_argument("--preset", default="deltaflow-av2-leaderboard", help="model preset (random weights)")
    args = ap.parse_args()
    if not FIXTURE.exists():
        sys.exit(f"{FIXTURE} not found: this benchmark needs ../shared beside the repository")
    import torch

    import deltaflow

    torch.manual_seed(0)
    model = deltaflow.load(args.preset, device="cpu")
    stream = deltaflow.FlowStream(model)
    load_before = os.getloadavg()[0]
    times, rss = [], {}
    for i, (points, pose, stamp) in enumerate(make_stream(args.scans)):
        t = time.perf_counter()
        flow = stream.push(points, pose, stamp)
        dt = time.perf_counter() - t
        if flow is not None:
            times.append(dt)
            if len(times) == args.warmup:
                rss["after_warmup_mb"] = rss_mb()
    rss["end_mb"] = rss_mb()
    steady = np.asarray(times[args.warmup:])
    p50, p95 = float(np.percentile(steady, 50)), float(np.percentile(steady, 95))
    res = {"preset": args.preset, "num_frames": model.num_frames, "scans": args.scans, "results": len(times),
           "p50_s": p50, "p95_s": p95, "max_s": float(steady.max()), "p95_over_p50": p95 / p50,
           "meets_latency_target": p95 / p50 <= 1.3, **rss, "rss_growth_mb": rss["end_mb"] - rss["after_warmup_mb"],
           "threads": torch.get_num_threads(), "load_average": [load_before, os.getloadavg()[0]]}
    print(f"FlowStream, {args.preset} ({model.num_frames} frames), {args.scans} scans, {len(steady)} results after "
          f"{args.warmup} warm-up, {res['threads']} threads, load average {load_before:.2f} → {os.getloadavg()[0]:.2f}")
    print(f"latency p50 {p50:.3f} s, p95 {p95:.3f} s, max {res['max_s']:.3f} s; p95/p50 {res['p95_over_p50']:.2f} "
          f"(target ≤ 1.3: {'ok' if res['meets_latency_target'] else 'MISS'})")
    print(f"resident memory {rss['after_warmup_mb']:.0f} MB after warm-up → {rss['end_mb']:.0f} MB at the end "
          f"({res['rss_growth_mb']:+.0f} MB)")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
