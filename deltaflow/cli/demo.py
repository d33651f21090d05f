"""``deltaflow demo``: the whole pipeline on bundled synthetic data, from nothing to metrics and a picture.

    simulate (raw AV2-layout logs) → preprocess av2 (HDF5) → fine-tune the bundled weights (deltaflow-sim)
    briefly on the training logs, as a user would on theirs, or train deltaflow-cpu-small from scratch
    where this build has no bundled weights → eval (bundled, fine-tuned and ego-motion flow, official
    metrics) → bird's-eye-view picture of the held-out frame with the most moving points

Each step is one of the ordinary sub-commands, run in-process with the same arguments a user would type,
so the demo shows exactly how to use them. Every step is resumable: rerunning the demo skips finished
logs, continues training from the last checkpoint and redoes only the cheap evaluation.
"""
from __future__ import annotations

import json
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("demo", help="simulate → preprocess → train → evaluate → picture, on synthetic data")
    p.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder (default demo_output)")
    p.add_argument("--train-logs", type=int, default=4, help="simulated training logs (default 4)")
    p.add_argument("--val-logs", type=int, default=1, help="simulated held-out logs (default 1)")
    p.add_argument("--frames", type=int, default=40, help="sweeps per log (default 40 = 4 s)")
    p.add_argument("--sim-preset", default="av2", help="LiDAR rig of the simulator (av2, hdl64, tiny)")
    p.add_argument("--preset", default="deltaflow-cpu-small", help="training preset (default deltaflow-cpu-small)")
    p.add_argument("--steps", type=int, default=None,
                   help=f"optimiser steps (default: {FINETUNE_STEPS} of fine-tuning from the bundled weights, else "
                        f"{SCRATCH_STEPS} from scratch: about 4.5 minutes on 2 idle cores, 0.43 s per step on "
                        f"≈100k-point sweeps)")
    p.add_argument("--from-scratch", action="store_true", help="train from a random initialisation even when "
                   "bundled weights are in this build")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated world and of training (default 0)")
    p.set_defaults(func=run)


FINETUNE_STEPS, SCRATCH_STEPS = 150, 600
BUNDLED = "deltaflow-sim"


def _step(title: str) -> float:
    print(f"\n=== {title}", flush=True)
    return time.perf_counter()


def _done(t0: float) -> None:
    print(f"    ({time.perf_counter() - t0:.1f} s)", flush=True)


def _cli(argv: list[str]) -> None:
    from deltaflow.cli.main import main

    print("    $ deltaflow " + " ".join(argv), flush=True)
    rc = main(argv)
    if rc:
        raise RuntimeError(f"step `deltaflow {' '.join(argv)}` failed with exit code {rc}")


def run(args) -> int:
    out: Path = args.out
    raw, data, runs, evals = out / "raw", out / "data", out / "runs", out / "eval"
    t_all = time.perf_counter()

    t0 = _step(f"1/5 simulate {args.train_logs} + {args.val_logs} synthetic logs of {args.frames} sweeps (10 Hz)")
    for split, n, seed in (("train", args.train_logs, args.seed), ("val", args.val_logs, args.seed + 1000)):
        _cli(["simulate", str(raw / split), "--logs", str(n), "--frames", str(args.frames), "--seed", str(seed),
              "--preset", args.sim_preset])
    _done(t0)

    t0 = _step("2/5 preprocess the raw logs with the Argoverse 2 pipeline (ground, GT flow, labels)")
    for split in ("train", "val"):
        _cli(["preprocess", "av2", str(raw / split), str(data / split)])
    _done(t0)

    from deltaflow.models.bundled import available_bundled

    start = None if args.from_scratch or BUNDLED not in available_bundled() else BUNDLED
    steps = args.steps or (FINETUNE_STEPS if start else SCRATCH_STEPS)
    ckpt = runs / "demo" / "checkpoints" / "last.ckpt"
    how = f"fine-tune the bundled {start} weights" if start else f"train {args.preset} from scratch"
    t0 = _step(f"3/5 {how} for {steps} steps on the CPU")
    if start is None and not args.from_scratch:
        print(f"    (this build has no bundled {BUNDLED} weights: training from a random initialisation)")
    # a rerun continues this run's checkpoint; the first run starts from the bundled weights
    origin = ["--resume", "last"] if ckpt.is_file() or start is None else ["--init", start]
    _cli(["train", "--preset", args.preset, "--data", str(data), *origin,
          f"train.output_dir={runs}", "train.run_name=demo", f"train.max_steps={steps}",
          "train.accelerator=cpu", "train.devices=1", f"train.seed={args.seed}"])
    if not ckpt.is_file():
        raise FileNotFoundError(f"training finished without {ckpt}")
    _done(t0)

    t0 = _step("4/5 evaluate on the held-out log: " + ("bundled, fine-tuned" if start else "trained ΔFlow")
               + " and ego-motion flow (official metrics)")
    results = {}
    methods = ([("bundled", start)] if start else []) + [("fine-tuned" if start else "deltaflow", str(ckpt)),
                                                          ("ego_motion", "ego-motion")]
    for name, source in methods:
        _cli(["eval", str(data / "val"), "--model", source, "--index", "flow", "--out", str(evals),
              "--name", name, "--restart", "--no-bucket-table", "--device", "cpu"])
        results[name] = json.loads((evals / f"{name}.json").read_text())
    _done(t0)

    t0 = _step("5/5 bird's-eye-view picture of the held-out frame with the most moving points")
    picture = draw_picture(ckpt, data / "val", out / "bev_flow.png")
    _done(t0)

    print("\n=== summary (held-out synthetic log, metres per frame)")
    print(f"    {'method':<12} {'three-way EPE':>14} {'mean dynamic normalized EPE':>28}")
    for name, res in results.items():
        dyn = res["bucketed"]["dynamic"]["mean"]
        print(f"    {name:<12} {res['threeway']['mean']:>14.4f} {('n/a' if dyn is None else f'{dyn:.4f}'):>28}")
    print(f"\n    raw logs      {raw}/{{train,val}}/<log_id>/")
    print(f"    HDF5 logs     {data}/{{train,val}}/<log_id>.h5")
    print(f"    checkpoint    {ckpt}   (deltaflow.load('{ckpt}'))")
    print(f"    TensorBoard   {runs / 'demo' / 'tensorboard'}")
    print(f"    metrics       {evals}/{{{','.join(results)}}}.{{json,csv}}")
    print(f"    picture       {picture}")
    print(f"    total time    {time.perf_counter() - t_all:.0f} s")
    return 0


def draw_picture(ckpt: Path, data_dir: Path, path: Path) -> Path:
    """Ground truth, prediction and error (residual flow) of the held-out frame with the most moving points."""
    import deltaflow
    from deltaflow.data.dataset import SceneFlowDataset
    from deltaflow.viz.bev import busiest_sample, save_sample_bev

    model = deltaflow.load(ckpt, device="cpu")
    ds = SceneFlowDataset(data_dir, num_frames=model.num_frames, index="flow")
    if len(ds) == 0:
        raise ValueError(f"{data_dir}: no labelled frames to draw")
    return save_sample_bev(path, model, ds[busiest_sample(ds)])
