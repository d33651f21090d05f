"""The GPU check, prepared for the day a CUDA machine is lent: one script, under 5 minutes.

Prints (each section also as one JSON line at the end):
1. spconv backend vs torch backend on the device: max |Δ| of the backbone output and of the flow on the
   real AV2 frame (reference fixture deltaflow_lb_small_5f, leaderboard grid 512×512×40);
2. reference-fixture parity on the device: every fixture of ../shared/fixtures loaded with no override,
   ``ego_precision="reference"``: max |Δ| to the reference's flow and points over 1e-4 m;
3. ΔFlow 5-frame latency end to end (``model.predict``, leaderboard preset, real frames), per frame,
   target ≤ 25 ms (the paper: ≈ 51 ms on an RTX 3090);
4. training-step peak memory at 2, 5 and 15 frames (forward + backward, leaderboard preset), target:
   15 frames ≤ 1.15 × 2 frames (CUDA: torch's peak allocated memory; CPU: not measured).

    python benchmarks/gpu_check.py [--device cuda] [--quick]

Install on the CUDA machine. The lent machines' image already holds PyTorch (2.11, CUDA 13), numpy,
scipy, h5py, pyarrow, lightning and tqdm, and has no network: download the rest here into an ignored
folder of the repo (``.whl``), carry it, and install from it:

    python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d .whl \
        spconv-cu126==2.3.8 cumm-cu126==0.7.11 pccm==0.4.16 ccimport==0.4.4 fire pydantic pydantic-core \
        annotated-types typing-inspection omegaconf antlr4-python3-runtime==4.9.3
    # on the machine, before this script:
    python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site:$PWD

(elsewhere: the torch build and the spconv-cu12x wheel of the machine's CUDA; spconv's cu126 build runs
on any driver of CUDA ≥ 12.6). With ``--device cpu`` every section except the CUDA-only memory figure runs on the
CPU, which is how tests/test_benchmarks.py keeps this script working without a GPU.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_speed import make_frames  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"
LATENCY_TARGET_MS = 25.0
MEMORY_TARGET = 1.15


def _fixture(name: str):
    inp = np.load(FIXTURES / name / "input.npz")
    n = int(inp["num_frames"])
    return ([inp[f"frame{i}"] for i in range(n)], [inp[f"pose{i}"] for i in range(n)],
            dict(np.load(FIXTURES / name / "expected.npz")))


def backend_parity(device: str) -> dict:
    """spconv vs the torch backend on ``device``, same weights, same real input."""
    import torch

    import deltaflow
    from deltaflow.models.base import frames_from_numpy
    from deltaflow.ops.backend import spconv_available, using_backend

    if not spconv_available():
        return {"skipped": "spconv not installed"}
    frames, poses, _ = _fixture("deltaflow_lb_small_5f")
    model = deltaflow.load(FIXTURES / "deltaflow_lb_small_5f" / "reference.ckpt", device=device)
    batch = frames_from_numpy(frames, poses, None, len(frames)).to(device)
    out = {}
    previous = torch.get_num_threads()
    if device == "cpu":
        torch.set_num_threads(1)   # spconv's CPU build is only right on one thread (README)
    try:
        for name in ("torch", "spconv"):
            with using_backend(name), torch.no_grad():
                out[name] = model(batch)
    finally:
        torch.set_num_threads(previous)
    a, b = out["torch"], out["spconv"]
    fa = dict(zip(a.extras["backbone_keys"].tolist(), a.extras["backbone_features"].cpu()))
    keys_b = b.extras["backbone_keys"].tolist()
    same_sites = sorted(fa) == sorted(keys_b)
    diff = max(float((fa[k] - f).abs().max()) for k, f in zip(keys_b, b.extras["backbone_features"].cpu())) \
        if same_sites else float("nan")
    return {"same_sites": same_sites, "backbone_max_abs_diff": diff,
            "flow_max_abs_diff": float((a.flow_total - b.flow_total).abs().max())}


def fixture_parity(device: str) -> list[dict]:
    import deltaflow

    rows = []
    for name in ("deltaflow_small_5f", "deltaflow_lb_small_5f", "flow4d_5f", "deflow_2f"):
        if not (FIXTURES / name).is_dir():
            continue
        frames, poses, exp = _fixture(name)
        model = deltaflow.load(FIXTURES / name / "reference.ckpt", device=device, ego_precision="reference")
        err = np.abs(model.predict(frames, poses) - exp["total_flow"]).max(axis=1)
        rows.append({"fixture": name, "max_abs_diff": float(err.max()), "points_over_1e-4": int((err > 1e-4).sum())})
    return rows


def latency(device: str, repeats: int) -> dict:
    import torch

    import deltaflow

    torch.manual_seed(0)
    model = deltaflow.load("deltaflow-av2-leaderboard", device=device)
    frames, poses = make_frames(5)
    for _ in range(3):
        model.predict(frames, poses)
    times = []
    for _ in range(repeats):
        if device != "cpu":
            torch.cuda.synchronize()
        t = time.perf_counter()
        model.predict(frames, poses)   # returns numpy: the device work is done when it returns
        times.append(time.perf_counter() - t)
    ms = 1000 * statistics.median(times)
    return {"median_ms_per_frame": ms, "best_ms": 1000 * min(times), "target_ms": LATENCY_TARGET_MS,
            "meets_target": ms <= LATENCY_TARGET_MS}


def training_memory(device: str, frame_counts=(2, 5, 15)) -> dict:
    import torch

    import deltaflow
    from deltaflow.data.batch import FlowLabels
    from deltaflow.losses import build_loss
    from deltaflow.models.base import frames_from_numpy

    rows = {}
    for n in frame_counts:
        torch.manual_seed(0)
        model = deltaflow.load("deltaflow-av2-leaderboard", device=device, num_frames=n).train()
        frames, poses = make_frames(n)
        batch = frames_from_numpy(frames, poses, None, n).to(device)
        loss_fn = build_loss({"name": "deflow"})
        cuda = device != "cpu"
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        t = time.perf_counter()
        pred = model(batch)
        m = pred.flow_ego.shape[0]
        labels = FlowLabels(pred.flow_ego.detach().clone(), torch.ones(m, dtype=torch.bool, device=device),
                            torch.zeros(m, dtype=torch.int64, device=device), torch.zeros(m, dtype=torch.int64, device=device))
        loss_fn(pred, labels, 0.1).total.backward()
        if cuda:
            torch.cuda.synchronize()
        rows[n] = {"step_s": time.perf_counter() - t,
                   "peak_mb": (torch.cuda.max_memory_allocated() - base) / 2**20 if cuda else None}
        del model, pred
    out = {"frames": rows}
    if rows[2]["peak_mb"]:
        out["ratio_15_vs_2"] = rows[max(frame_counts)]["peak_mb"] / rows[2]["peak_mb"]
        out["meets_target"] = out["ratio_15_vs_2"] <= MEMORY_TARGET
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="cuda (default) or cpu (every section but CUDA memory)")
    ap.add_argument("--repeats", type=int, default=30, help="timed predicts for the latency")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, 2 and 5 frames of memory (CPU tests)")
    args = ap.parse_args()
    import torch

    if args.device != "cpu" and not torch.cuda.is_available():
        sys.exit("no CUDA device here: run with --device cpu to check the script itself")
    if not FIXTURES.is_dir():
        sys.exit(f"{FIXTURES} not found: the check needs ../shared beside the repository")
    t0 = time.perf_counter()
    name = torch.cuda.get_device_name(0) if args.device != "cpu" else "cpu"
    print(f"device {name}, torch {torch.__version__}")
    report = {"device": name, "torch": torch.__version__}

    report["backend_parity"] = backend_parity(args.device)
    print("1. spconv vs torch backend:", json.dumps(report["backend_parity"]))
    report["fixture_parity"] = fixture_parity(args.device)
    print("2. reference fixtures, ego_precision='reference':")
    for r in report["fixture_parity"]:
        print(f"   {r['fixture']:<24} max |Δ| {r['max_abs_diff']:.2e} m, {r['points_over_1e-4']} points over 1e-4 m")
    report["latency"] = latency(args.device, 5 if args.quick else args.repeats)
    lat = report["latency"]
    print(f"3. ΔFlow 5 frames end to end: {lat['median_ms_per_frame']:.1f} ms per frame (best {lat['best_ms']:.1f}; "
          f"target ≤ {LATENCY_TARGET_MS:g} ms)")
    report["training_memory"] = training_memory(args.device, (2, 5) if args.quick else (2, 5, 15))
    mem = report["training_memory"]
    for n, r in mem["frames"].items():
        peak = "n/a (CPU)" if r["peak_mb"] is None else f"{r['peak_mb']:.0f} MB"
        print(f"4. training step, {n:>2} frames: {r['step_s']:.3f} s, peak {peak}")
    if "ratio_15_vs_2" in mem:
        print(f"   15 vs 2 frames memory: {mem['ratio_15_vs_2']:.2f}× (target ≤ {MEMORY_TARGET}×)")
    report["seconds"] = time.perf_counter() - t0
    print(f"done in {report['seconds']:.0f} s")
    print(json.dumps(report, default=str))


if __name__ == "__main__":
    main()
