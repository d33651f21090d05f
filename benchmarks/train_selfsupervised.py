"""Self-supervised ΔFlow (SeFlow, TeFlow recipes) on simulated logs vs supervised, scored on held-out logs.

    python benchmarks/train_selfsupervised.py [--seed S] [--minutes M] [--out DIR]

1. simulates and preprocesses training and held-out logs (benchmarks/train_synthetic.py's
   ``prepare_data``, cached in DIR);
2. labels the training logs for self-supervision (``deltaflow label``: DUFOMap + component vote +
   HDBSCAN), timed per sweep, and scores DUFOMap's dynamic labels against the simulator's true dynamic
   points (non-ground points whose ground-truth flow minus ego flow is ≥ 0.05 m/frame, the metric's
   dynamic threshold) — precision and recall over all points and within 35 m (the scored region);
3. trains deltaflow-cpu-small (5 frames) three times, each in its own process, the same number of
   steps (set from measured step times so that together they fit in M minutes): SeFlow and TeFlow
   (``deltaflow-seflow-cpu-small`` / ``deltaflow-teflow-cpu-small``: the training logs' ground-truth
   flow is never read, only the self-supervision labels) and supervised (the ΔFlow loss on the
   ground truth, for the gap);
4. scores ego-motion flow and the three models on the held-out logs (three-way EPE, Mean Dynamic
   normalized EPE per class), then prints the results, last, as one JSON line.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import train_synthetic  # noqa: E402
from train_synthetic import peak_rss_mib, prepare_data  # noqa: E402

VARIANTS = {   # name → (preset, overrides)
    "seflow_5f": ("deltaflow-seflow-cpu-small", []),
    "teflow_5f": ("deltaflow-teflow-cpu-small", []),
    "supervised_5f": ("deltaflow-cpu-small", []),
}
DYNAMIC_M_PER_FRAME = 0.05


def label_and_score(h5_dir: Path) -> dict:
    """Label every training log; DUFOMap precision/recall against the ground truth (read only here)."""
    from deltaflow.data import schema
    from deltaflow.data.h5io import open_log
    from deltaflow.data.selfsupervised import LabelConfig, label_logs

    t = time.perf_counter()
    summaries = label_logs(h5_dir, LabelConfig(), progress=False)
    wall = time.perf_counter() - t
    failed = [s for s in summaries if s.error]
    if failed:
        raise RuntimeError(f"labelling failed: {failed[0].path}: {failed[0].error}")
    done = [s for s in summaries if not s.skipped]
    counts = {"all": np.zeros(3), "35m": np.zeros(3)}   # tp, fp, fn
    for s in summaries:
        with open_log(s.path) as r:
            for ts in r.group_keys:
                if not r.has(ts, schema.FLOW):
                    continue
                p = r.read(ts, schema.LIDAR).astype(np.float64)
                T = r.read(ts, schema.EGO_MOTION)
                residual = np.linalg.norm(r.read(ts, schema.FLOW) - (p @ T[:3, :3].T + T[:3, 3] - p), axis=1)
                truth = residual >= DYNAMIC_M_PER_FRAME
                keep = r.read(ts, schema.FLOW_IS_VALID).astype(bool) & ~r.read(ts, schema.GROUND_MASK).astype(bool)
                label = r.read(ts, schema.SSL_DYNAMIC).astype(bool)
                for key, m in (("all", keep), ("35m", keep & (np.abs(p[:, :2]).max(axis=1) <= 35.0))):
                    counts[key] += [(label & truth & m).sum(), (label & ~truth & m).sum(), (~label & truth & m).sum()]
    # a cached log carries the seconds its labelling took (older files do not: left out of the figure)
    timed = [s for s in summaries if s.seconds > 0]
    out = {"sweeps": int(sum(s.sweeps for s in summaries)),
           "seconds_per_sweep": (sum(s.seconds for s in timed) / sum(s.sweeps for s in timed)) if timed else None,
           "sweeps_timed": int(sum(s.sweeps for s in timed)), "cached_logs": len(summaries) - len(done),
           "wall_s": wall, "clusters": int(sum(s.clusters for s in summaries)),   # cached logs count theirs
           "dynamic_share": float(sum(s.dynamic_points for s in summaries) / max(1, sum(s.points for s in summaries)))}
    for key, (tp, fp, fn) in counts.items():
        sfx = "" if key == "all" else "_35m"
        out[f"precision{sfx}"] = float(tp / max(1, tp + fp))
        out[f"recall{sfx}"] = float(tp / max(1, tp + fn))
    return out


COMMON_OVERRIDES: list[str] = []   # --override, applied to every variant (set in main and in each child)


def _config(name: str, out: Path, seed: int, extra: list[str] | None = None):
    from deltaflow.train.config import load_run_config

    preset, overrides = VARIANTS[name]
    return load_run_config(preset, overrides + COMMON_OVERRIDES + ["data.val=null", f"train.seed={seed}", f"train.output_dir={out / 'runs'}",
                                                f"train.run_name={name}", "train.progress_bar=false",
                                                "train.max_epochs=1000", *(extra or [])])


def calibrate(name: str, out: Path, seed: int, steps: int) -> dict:
    """Child process: median seconds per training step (loading, forward, loss, backward, Adam)."""
    import lightning as L

    from deltaflow.train.module import SceneFlowModule

    cfg = _config(name, out, seed)
    L.seed_everything(seed, verbose=False)
    module = SceneFlowModule(cfg.to_dict())
    loader = train_synthetic.training_loader(cfg, out / "h5", seed)   # self-supervised index and labels from the preset
    times = train_synthetic._time_steps(module, loader, max(1, steps) + 2)
    return {"variant": name, "step_s": float(np.median(times[2:]))}


def train_variant(name: str, out: Path, steps: int, seconds_cap: float, seed: int) -> dict:
    from deltaflow.train.datamodule import SceneFlowDataModule
    from deltaflow.train.run import train

    cfg = _config(name, out, seed, [f"train.max_steps={steps}"])
    dm = SceneFlowDataModule(cfg.data, out / "h5", cfg.model.num_frames, seed=seed)
    dm.setup("fit")
    print(f"[{name}] {steps} steps ({dm.train_batches_per_epoch()} steps/epoch), cap {seconds_cap:.0f} s", flush=True)
    t = time.time()
    trainer, module = train(cfg, out / "h5", datamodule=dm, max_time={"seconds": int(seconds_cap)},
                            enable_model_summary=False)
    wall = time.time() - t
    torch.save({"config": cfg.to_dict(), "state_dict": module.model.state_dict()}, out / f"{name}.pt")
    return {"variant": name, "steps": int(trainer.global_step), "steps_planned": steps, "train_s": wall,
            "step_s_mean": wall / max(1, trainer.global_step), "peak_rss_mib": peak_rss_mib(),
            "final_loss": float(trainer.callback_metrics.get("train/loss", math.nan))}


def run_child(extra: list[str], args, timeout: float) -> dict | None:
    return train_synthetic.run_child(extra, args, timeout, script=__file__,
                                     common=["--calibrate-steps", str(args.calibrate_steps),
                                             *(x for o in args.override for x in ("--override", o))])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=30.0, help="training budget of the three variants together")
    ap.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "deltaflow_train_selfsupervised"),
                    help="work folder (simulated, preprocessed and labelled logs are cached there)")
    ap.add_argument("--train-logs", type=int, default=32,
                    help="simulated training logs (32, as train_synthetic.py: unlabelled logs are cheap; with 12, "
                         "supervised training was measured 0.055 Mean Dynamic worse at equal steps)")
    ap.add_argument("--frames-per-log", type=int, default=30)
    ap.add_argument("--heldout-logs", type=int, default=8,
                    help="simulated held-out logs (8: with 2, one model's Mean Dynamic ranged 0.34–0.58 over three "
                         "seeds' held-out sets, more than the methods differ; the first two are those of a 2-log run)")
    ap.add_argument("--heldout-frames", type=int, default=40)
    ap.add_argument("--sim-preset", default="av2")
    ap.add_argument("--steps", type=int, default=0, help="steps per variant (default: from --minutes)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help=f"comma-separated subset of {', '.join(VARIANTS)} to train (the budget is split over them)")
    ap.add_argument("--eval-frames", type=int, default=160,
                    help="held-out frames scored per variant, evenly spaced over the held-out logs")
    ap.add_argument("--calibrate-steps", type=int, default=12, help="timed steps per variant (after 2 untimed)")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every variant, e.g. data.augment.rotate_z_p=0.5 (repeatable)")
    ap.add_argument("--child-train", help=argparse.SUPPRESS)
    ap.add_argument("--child-seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--child-steps", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--child-calibrate", help=argparse.SUPPRESS)
    args = ap.parse_args()
    COMMON_OVERRIDES[:] = args.override
    if args.child_train or args.child_calibrate:
        out = Path(args.out)
        res = (train_variant(args.child_train, out, args.child_steps, args.child_seconds, args.seed) if args.child_train
               else calibrate(args.child_calibrate, out, args.seed, args.calibrate_steps))
        print("CHILD_RESULT " + json.dumps(res), flush=True)
        return 0

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown or not variants:
        ap.error(f"--variants: unknown {unknown or 'empty list'}; choose from {', '.join(VARIANTS)}")
    tag = (f"seed{args.seed}-{args.train_logs}x{args.frames_per_log}+{args.heldout_logs}x{args.heldout_frames}"
           f"-{args.sim_preset}")
    out = Path(args.out) / tag
    args.out = str(out)
    from deltaflow.config import ConfigError

    for name in variants:                  # a bad --override fails here, before any simulation
        try:
            _config(name, out, args.seed)
        except ConfigError as e:
            ap.error(f"--override: {e}")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    cached = {split: len(list((out / "h5" / split).glob("*.h5"))) for split in ("train", "heldout")}
    if cached == {"train": args.train_logs, "heldout": args.heldout_logs}:
        # preprocessed logs of an earlier run (the simulator may have changed since: they are kept as made)
        print(f"[data] reusing the preprocessed logs in {out / 'h5'}", flush=True)
    else:
        prepare_data(out, args.seed, args.train_logs, args.heldout_logs, args.frames_per_log, args.heldout_frames,
                     args.sim_preset)
    labels = label_and_score(out / "h5" / "train")
    per_sweep = ("not timed (labelled before timings were recorded)" if labels["seconds_per_sweep"] is None
                 else f"{labels['seconds_per_sweep']:.3f} s/sweep")
    if labels["cached_logs"]:
        per_sweep += f", {labels['cached_logs']} logs labelled by an earlier run"
    print(f"[label] {labels['sweeps']} sweeps, {per_sweep}, DUFOMap dynamic precision {labels['precision']:.3f} recall {labels['recall']:.3f} "
          f"(within 35 m: {labels['precision_35m']:.3f} / {labels['recall_35m']:.3f}), load {os.getloadavg()}",
          flush=True)

    steps, training, results = train_synthetic.train_and_score(variants, args, out, run_child, min_steps=5,
                                                               name_width=14)
    summary = {name: {"threeway_mean": r["threeway_mean"], "dynamic_mean": r["dynamic_mean"], "dynamic": r["dynamic"]}
               for name, r in results.items()}
    ratios = {}
    sup = summary.get("supervised_5f", {}).get("dynamic_mean")
    for name in ("seflow_5f", "teflow_5f"):
        if name in summary and sup:
            ratios[f"{name}_over_supervised_dynamic"] = summary[name]["dynamic_mean"] / sup
    summary["ratios"] = ratios
    summary["label"] = labels
    summary["label_seconds_per_sweep"] = labels["seconds_per_sweep"]
    summary["dufomap_precision"] = labels["precision"]
    summary["dufomap_recall"] = labels["recall"]
    summary["training"] = training
    summary["settings"] = {"seed": args.seed, "minutes": args.minutes, "steps_per_variant": steps,
                           "overrides": args.override,
                           "train_logs": args.train_logs, "frames_per_log": args.frames_per_log,
                           "heldout_logs": args.heldout_logs, "heldout_frames": args.heldout_frames,
                           "eval_frames": args.eval_frames,
                           "train_s_total": sum(r["train_s"] for r in training.values() if r),
                           "wall_s": time.time() - t_start,
                           "loadavg": os.getloadavg()}
    print(train_synthetic.json_line(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
