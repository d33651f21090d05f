"""Self-supervised fine-tuning from the bundled weights on a rig they never saw (issue #34 item 4).

    python benchmarks/finetune_unseen_rig.py [--steps 200] [--train-logs 4] [--seed 7] [--out DIR]
                                             [--label-args "--resolution 0.2 ..."]
                                             [--override train.freeze_batchnorm=true train.lr=0.0002 ...]

The rig: one 32-beam unit like nuScenes' Velodyne HDL-32E (−30.67° … +10.67°, 1.33° apart, 0.33° azimuth
steps, 1.84 m up, 70 m range), which none of the pretraining rigs is (benchmarks/pretrain.py: AV2's two
VLP-32C, HDL-64E, OS1-128, VLP-16, Waymo's TOP). Its logs are simulated with the pretraining's domain
randomisation and preprocessed with the AV2 pipeline.

1. the training logs are labelled for self-supervision (``deltaflow label``: DUFOMap + HDBSCAN); their
   ground-truth flow is never read by the training (``data.train_index=ssl``);
2. ``deltaflow train --preset deltaflow-teflow-cpu-small --init deltaflow-sim --data DIR`` for ``--steps``
   steps — the README's documented path for a new sensor;
3. the held-out log of the same rig is scored (official three-way EPE, Mean Dynamic) for ego-motion flow,
   the bundled weights before and the fine-tuned weights after. Prints the table and one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def hdl32_rig(height_m: float = 1.84):
    from deltaflow.sim.config import LidarConfig, LidarUnitConfig, SimConfig

    elevations = np.linspace(-30.67, 10.67, 32).round(3).tolist()
    return SimConfig(lidar=LidarConfig(units=[LidarUnitConfig(
        name="up_lidar", elevations_deg=elevations, azimuth_step_deg=0.33, translation_m=(0.0, 0.0, height_m))],
        max_range_m=70.0))


def main() -> int:
    import deltaflow
    from deltaflow.cli.main import main as cli
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.metrics import evaluate_logs
    from deltaflow.sim import simulate_dataset
    from deltaflow.sim.randomise import DomainRandomisation

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--train-logs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--height", type=float, default=1.84, help="the unit's mounting height in metres")
    ap.add_argument("--label-args", default="", help="options of `deltaflow label`, one string (e.g. '--resolution 0.3')")
    ap.add_argument("--override", nargs="*", default=[], help="config overrides of the fine-tuning (key=value)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="deltaflow-unseen-rig-"))
    t0 = time.time()
    rig, dr = hdl32_rig(args.height), DomainRandomisation()
    for split, n, seed, frames in (("train", args.train_logs, args.seed, args.frames), ("heldout", 1, args.seed + 500, 40)):
        simulate_dataset(out / "raw" / split, num_logs=n, num_frames=frames, seed=seed, preset=rig, randomise=dr,
                         progress=False)
        s = preprocess_av2(out / "raw" / split, out / "h5" / split, workers=2, progress=False, write_index=False,
                           trust_poses=True)
        if not s.ok:
            raise RuntimeError(f"preprocessing {split} failed: {s}")
    print(f"[data] {args.train_logs} training logs + 1 held-out log of the HDL-32E-like rig ({time.time() - t0:.0f} s)",
          flush=True)
    t = time.time()
    if cli(["label", str(out / "h5" / "train"), "--no-progress", *args.label_args.split()]) != 0:
        raise RuntimeError("labelling failed")
    print(f"[label] {time.time() - t:.0f} s", flush=True)
    t = time.time()
    rc = cli(["train", "--preset", "deltaflow-teflow-cpu-small", "--init", "deltaflow-sim", "--data", str(out / "h5"),
              f"train.max_steps={args.steps}", "train.max_epochs=1000", f"train.output_dir={out / 'runs'}",
              "train.run_name=unseen", "train.progress_bar=false", "train.log_every_n_steps=50", "data.val=null",
              *args.override])
    if rc:
        raise RuntimeError(f"fine-tuning exited {rc}")
    train_s = time.time() - t
    models = {"ego_motion": deltaflow.load("ego-motion", device="cpu"),
              "bundled (before)": deltaflow.load("deltaflow-sim", device="cpu"),
              "fine-tuned (after)": deltaflow.load(out / "runs" / "unseen" / "checkpoints" / "last.ckpt", device="cpu")}
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    res = {}
    for name, model in models.items():
        r = evaluate_logs(out / "h5" / "heldout", model=model, index="eval")
        t3 = r["threeway"]
        res[name] = {"threeway": t3["mean"], "FD": t3["FD"], "FS": t3["FS"], "BS": t3["BS"],
                     "dynamic_mean": r["bucketed"]["dynamic"]["mean"]}
    print(f"\nheld-out log of the unseen HDL-32E-like rig; TeFlow fine-tuning {args.steps} steps in {train_s:.0f} s; "
          f"load average {load}")
    print(f"  {'model':20s} {'three-way':>9s} {'FD':>7s} {'FS':>7s} {'BS':>7s} {'Mean Dyn':>8s}")
    for name, r in res.items():
        print(f"  {name:20s} {r['threeway']:9.4f} {r['FD']:7.4f} {r['FS']:7.4f} {r['BS']:7.4f} {r['dynamic_mean']:8.3f}")
    print(json.dumps({"steps": args.steps, "train_s": train_s, "load": load, "results": res}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
