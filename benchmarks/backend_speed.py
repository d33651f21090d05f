"""Sparse-conv backends on the leaderboard MinkUNet: forward time and agreement.

Runs the backbone of ``deltaflow-av2-leaderboard`` (random init, seeded) on the Δ tensor of the
fixture's real 5-frame input with the pure-PyTorch backend at 1 and 2 threads and, where spconv's CPU
wheel is installed, with spconv at 1 thread (spconv's CPU scatter is unreliable with more threads:
see the issue). Median of ``--repeats`` interleaved rounds (each runs every configuration once) after
one warm-up round; kernel maps are built inside each timed forward for both backends.

    python benchmarks/backend_speed.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import torch

    import deltaflow
    from deltaflow.models.base import frames_from_numpy
    from deltaflow.ops.backend import using_backend
    from deltaflow.ops.sparse_tensor import SparseTensor
    from deltaflow.ops.voxelize import coords_from_keys
    from model_speed import FIXTURE, make_frames

    if not FIXTURE.exists():
        sys.exit(f"{FIXTURE} not found: this benchmark needs ../shared beside the repository")
    torch.manual_seed(0)
    threads_before = torch.get_num_threads()
    model = deltaflow.load("deltaflow-av2-leaderboard", device="cpu")
    frames, poses = make_frames(5)
    with torch.no_grad():
        out = model(frames_from_numpy(frames, poses, None, 5))
    grid = model.config.grid_size
    feats, coords = out.extras["delta_features"], coords_from_keys(out.extras["delta_keys"], grid)

    def forward(backend: str, threads: int):
        torch.set_num_threads(threads)
        with torch.no_grad(), using_backend(backend), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = SparseTensor(feats, coords, grid, 1)
            t = time.perf_counter()
            y = model.backbone(x)
            return time.perf_counter() - t, y

    try:
        import spconv  # noqa: F401
        have_spconv = True
    except ImportError:
        have_spconv = False
    configs = ([("spconv", 1)] if have_spconv else []) + [("torch", 1), ("torch", 2)]
    times: dict = {c: [] for c in configs}
    outputs: dict = {}
    for i in range(args.repeats + 1):  # interleaved rounds, the first a warm-up
        for c in configs:
            t, y = forward(*c)
            if i:
                times[c].append(t)
            outputs[c] = y.features[torch.argsort(y.keys)]
    torch.set_num_threads(threads_before)
    rows, ref = [], outputs.get(("spconv", 1))
    for backend, threads in configs:
        row = {"backend": "spconv (CPU wheel)" if backend == "spconv" else backend, "threads": threads,
               "seconds": statistics.median(times[backend, threads])}
        if ref is not None and backend == "torch":
            row["max_abs_diff_vs_spconv"] = float((outputs[backend, threads] - ref).abs().max())
        rows.append(row)
    print(f"leaderboard MinkUNet on {feats.shape[0]} Δ voxels, median of {args.repeats}")
    for r in rows:
        extra = f"  max |Δ| vs spconv {r['max_abs_diff_vs_spconv']:.2e}" if "max_abs_diff_vs_spconv" in r else ""
        print(f"{r['backend']:>20s} {r['threads']} thread(s): {r['seconds']:.3f} s{extra}")
    if have_spconv:
        print(f"torch / spconv at 1 thread: {rows[1]['seconds'] / rows[0]['seconds']:.2f}×; torch at 2 threads / "
              f"spconv at 1 (the only thread count at which its CPU build is correct): "
              f"{rows[2]['seconds'] / rows[0]['seconds']:.2f}×")
    print(json.dumps({"voxels": int(feats.shape[0]), "rows": rows}))


if __name__ == "__main__":
    main()
