"""Train the CPU preset on simulated logs and score it on held-out simulated logs.

    python benchmarks/train_synthetic.py [--seed S] [--minutes M] [--out DIR] [--frames 2 3 5 8]

1. simulates ``--train-logs`` training logs of ``--frames-per-log`` sweeps (seed S) and
   ``--heldout-logs`` held-out logs of ``--heldout-frames`` sweeps (seed S + 1000) with deltaflow.sim,
   preprocesses them to HDF5 (cached in DIR, resumable);
2. trains deltaflow-cpu-small three times, in turn, each in its own process so its peak memory is
   its own: ΔFlow 5 frames, ΔFlow 2 frames, ΔFlow 5 frames with the DeFlow loss only. All three train
   the same number of steps (a fair comparison), set from measured step times so that together they
   fit in M minutes; the cosine schedule spans those steps (``--frames 2 3 5 8``: ΔFlow at each of these
   frame counts instead, the frame-count curve);
3. scores ego-motion flow and the three models on the held-out logs with SceneFlowEvaluator
   (official three-way EPE and Mean Dynamic normalized EPE);
4. prints step time and peak memory per preset (``--profile-presets``, a few steps each), then the
   results, last, as one JSON line.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VARIANTS = {
    "deltaflow_5f": ["model.num_frames=5"],
    "deltaflow_2f": ["model.num_frames=2"],
    "deltaflow_5f_deflow_loss": ["model.num_frames=5", "train.loss.name=deflow"],
}
FRAME_VARIANT = re.compile(r"frames_deltaflow_(\d+)f")   # --frames: ΔFlow at N frames, the full loss
PRESET = "deltaflow-cpu-small"
CALIBRATION_ROUNDS = 2


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def prepare_data(out: Path, seed: int, train_logs: int, heldout_logs: int, frames: int, heldout_frames: int,
                 sim_preset: str):
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset

    for split, n, s, n_frames in (("train", train_logs, seed, frames),
                                  ("heldout", heldout_logs, seed + 1000, heldout_frames)):
        raw, h5 = out / "raw" / split, out / "h5" / split
        t = time.time()
        simulate_dataset(raw, num_logs=n, num_frames=n_frames, seed=s, preset=sim_preset, progress=True)
        summary = preprocess_av2(raw, h5, progress=True)
        if not summary.ok:
            raise RuntimeError(f"preprocessing {raw} failed: {summary}")
        print(f"[data] {split}: {n} logs × {n_frames} frames (seed {s}) in {time.time() - t:.0f} s → {h5}", flush=True)


def run_config(overrides: list[str]):
    from deltaflow.train.config import load_run_config

    return load_run_config(PRESET, overrides)


def json_line(obj) -> str:
    """``obj`` as one line of strict JSON: a NaN figure (a class absent from the held-out frames) is null."""
    from deltaflow.metrics.report import nan_to_none

    return json.dumps(nan_to_none(obj), allow_nan=False)


def _time_steps(module, loader, steps: int) -> list[float]:
    """Seconds per optimiser step on real batches: loading + collate, forward, loss, backward, Adam.
    The loader starts over when it runs out (a small training set has fewer batches than ``steps``)."""
    opt = torch.optim.Adam(module.parameters(), lr=1e-4)
    times = []
    module.train()
    it = iter(loader)
    for _ in range(steps):
        t = time.perf_counter()
        batch = next(it, None)
        if batch is None:
            it = iter(loader)
            batch = next(it, None)
            if batch is None:
                raise RuntimeError("the training set has no samples to time a step on")
        out = module.compute_loss(module.model(batch.frames), batch)
        opt.zero_grad()
        out.total.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return times


def training_loader(cfg, data_dir: Path, seed: int) -> torch.utils.data.DataLoader:
    """Shuffled batches of the training split under ``data_dir`` as the training run reads them: the
    datamodule's dataset (the preset's augmentation: the height offset pushes about a quarter of the
    points above the range, and timing raw sweeps overstated a step 1.24×), batch size and loader
    workers (loading overlaps the step there). Random batches: the first frames of a log repeat their
    history and run faster than the rest."""
    from deltaflow.data.dataset import collate
    from deltaflow.train.datamodule import SceneFlowDataModule

    dm = SceneFlowDataModule(cfg.data, data_dir, cfg.model_config_obj().num_frames, seed=seed)
    dm.setup("fit")
    return torch.utils.data.DataLoader(dm.train_dataset, batch_size=cfg.data.batch_size, shuffle=True,
                                       num_workers=cfg.data.num_workers, collate_fn=collate,
                                       generator=torch.Generator().manual_seed(seed))


def variant_overrides(name: str) -> list[str]:
    m = FRAME_VARIANT.fullmatch(name)
    return [f"model.num_frames={int(m.group(1))}"] if m else VARIANTS[name]


def _variant_config(name: str, out: Path, seed: int, extra: list[str] | None = None, recipe: list[str] = ()):
    """``recipe``: ``--override`` overrides, applied to every variant before its own (the variants stay what they are)."""
    return run_config([*recipe] + variant_overrides(name) + ["data.val=null", f"train.seed={seed}", f"train.output_dir={out / 'runs'}",
                                        f"train.run_name={name}", "train.progress_bar=false",
                                        "train.max_epochs=1000", *(extra or [])])


def calibrate(name: str, out: Path, seed: int, recipe: list[str] = ()) -> dict:
    """Runs in a child process of its own (as its training will): median seconds per training step of
    one variant, 3 warm-up + 12 steps. Timing all variants in one process was measured to overstate
    the later ones (2 frames: 0.35 s calibrated, 0.24 s in training), which cut everyone's steps."""
    import lightning as L

    from deltaflow.train.module import SceneFlowModule

    cfg = _variant_config(name, out, seed, recipe=recipe)
    L.seed_everything(seed, verbose=False)
    probe = SceneFlowModule(cfg.to_dict())
    loader = training_loader(cfg, out / "h5", seed)
    return {"variant": name, "step_s": float(np.median(_time_steps(probe, loader, 15)[3:]))}


def train_variant(name: str, out: Path, steps: int, seconds_cap: float, seed: int, recipe: list[str] = ()) -> dict:
    """Runs in a child process: train ``steps`` steps (cosine over them), save the weights, report."""
    from deltaflow.train.datamodule import SceneFlowDataModule
    from deltaflow.train.run import train

    cfg = _variant_config(name, out, seed, [f"train.max_steps={steps}"], recipe=recipe)
    dm = SceneFlowDataModule(cfg.data, out / "h5", cfg.model_config_obj().num_frames, seed=seed)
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


def profile_preset(preset: str, out: Path, steps: int) -> dict:
    """Runs in a child process: step time and peak memory of one training step of ``preset``."""
    from deltaflow.data.dataset import SceneFlowDataset, collate
    from deltaflow.train.config import load_run_config
    from deltaflow.train.module import SceneFlowModule

    cfg = load_run_config(preset)
    ds = SceneFlowDataset(out / "h5" / "train", cfg.model_config_obj().num_frames)
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.data.batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0), collate_fn=collate)
    module = SceneFlowModule(cfg.to_dict())
    if torch.cuda.is_available():
        module = module.cuda()
    times = _time_steps(module, loader, steps + 1)[1:]
    return {"preset": preset, "batch_size": cfg.data.batch_size, "step_s": float(np.median(times)),
            "steps_timed": len(times), "peak_rss_mib": peak_rss_mib(),
            "parameters": sum(p.numel() for p in module.model.parameters()), "device": "cpu"}


def ego_prediction(batch):
    from deltaflow.data.batch import FlowPrediction

    f = batch.frames
    b = f.batch_index(f.num_frames - 2)
    T = (torch.linalg.inv(f.poses[:, -1]) @ f.poses[:, -2])[b]
    p = f.points[-2].to(torch.float64)
    ego = (torch.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3] - p).float()
    return FlowPrediction(flow_total=ego, flow_ego=ego, flow_residual=torch.zeros_like(ego), offsets=f.offsets[-2],
                          in_range=torch.zeros(len(p), dtype=torch.bool), num_delta_voxels=0)


def score_frames(out: Path, name: str | None, max_frames: int, split: str = "heldout") -> tuple[list, list[str]]:
    """One SceneFlowEvaluator per held-out frame (``max_frames`` spread evenly over the split) for the
    weights ``out/<name>.pt`` (None: ego-motion flow), and each frame's log. Per frame, so that two
    models are compared on the same frames and resampled together (:func:`paired_bootstrap`)."""
    from deltaflow.data.dataset import SceneFlowDataset, collate
    from deltaflow.metrics import SceneFlowEvaluator

    model, num_frames = None, 2
    if name is not None:
        model = load_weights(out / f"{name}.pt")
        num_frames = model.config.num_frames
    ds = SceneFlowDataset(out / "h5" / split, num_frames, index="flow")
    picks = np.unique(np.linspace(0, len(ds) - 1, min(max_frames, len(ds))).round().astype(int))
    evs, logs = [], []
    with torch.no_grad():
        for i in picks:
            batch = collate([ds[int(i)]])
            pred = ego_prediction(batch) if model is None else model(batch.frames)
            ev = SceneFlowEvaluator()
            ev.add_batch(pred, batch)
            evs.append(ev)
            logs.append(ds.frame_index.logs[ds.entries[int(i)][0]].path.stem)
    return evs, logs


def load_weights(path: Path):
    from deltaflow.models.registry import build_config, build_model

    saved = torch.load(path, weights_only=False)
    model = build_model(build_config(saved["config"]["model"]))
    model.load_state_dict(saved["state_dict"])
    return model.eval()


def merged(evs):
    from deltaflow.metrics import SceneFlowEvaluator

    total = SceneFlowEvaluator()
    for e in evs:
        total.merge(e)
    return total


def dynamic_mean(evs) -> float:
    return float(merged(evs).compute()["bucketed"]["dynamic"]["mean"])


def paired_bootstrap(ev_a: list, ev_b: list, rounds: int = 1000, seed: int = 0) -> list[float]:
    """5th and 95th percentiles of Mean Dynamic B / A − 1 over the frames resampled with replacement (the
    same frames for both): how far the choice of held-out frames alone moves the comparison."""
    rng = np.random.default_rng(seed)
    n = len(ev_a)
    ratios = []
    for _ in range(rounds):
        idx = rng.integers(0, n, n)
        ratios.append(dynamic_mean([ev_b[i] for i in idx]) / dynamic_mean([ev_a[i] for i in idx]) - 1.0)
    return [float(v) for v in np.percentile(ratios, [5, 95])]


def summarise(evs: list, logs: list[str], seconds: float) -> dict:
    res = merged(evs).compute()
    dyn = res["bucketed"]["dynamic"]
    per_log = {lg: dynamic_mean([e for e, g in zip(evs, logs) if g == lg]) for lg in sorted(set(logs))}
    return {"threeway_mean": res["threeway"]["mean"], "dynamic_mean": dyn["mean"],
            "dynamic": {k: v for k, v in dyn.items() if k != "mean"},
            "threeway": {k: res["threeway"][k] for k in ("FD", "FS", "BS")},
            "dynamic_mean_per_log": per_log, "frames": len(evs), "eval_s": seconds}


def evaluate(out: Path, name: str | None, max_frames: int) -> dict:
    t = time.time()
    evs, logs = score_frames(out, name, max_frames)
    return summarise(evs, logs, time.time() - t)


def train_and_score(names: list[str], args, out: Path, run_child_fn, min_steps: int,
                    name_width: int, budget_share: float = 1.0,
                    comparisons: list[tuple[str, str]] = ()) -> tuple[int, dict, dict]:
    """Calibrate each variant's step time in a child, train them all the same number of steps (from
    ``args.steps``, else fitted to ``budget_share`` of ``args.minutes`` together), then score ego-motion
    flow and each trained variant on the held-out logs, and each pair (A, B) of ``comparisons`` on the
    same frames with a paired bootstrap. ``run_child_fn(extra, args, timeout)`` runs the calling
    benchmark's children. Returns (steps, training results by name, scores by name)."""
    # Two rounds, interleaved (A B C A B C), each variant's faster median kept: on a shared host a burst of
    # load during one child's few timed steps overstated its step time by 35–60 % and left a third of the
    # budget unused; a burst rarely hits the same variant in both rounds.
    rounds = {name: [] for name in names}
    for _ in range(CALIBRATION_ROUNDS):
        for name in names:
            res = run_child_fn(["--child-calibrate", name], args, timeout=900)
            if not res:
                raise RuntimeError(f"calibration of {name} failed")
            rounds[name].append(res["step_s"])
    step_s = {name: min(times) for name, times in rounds.items()}
    print(f"[calibrate] s/step per round {json.dumps({k: [round(t, 3) for t in v] for k, v in rounds.items()})}",
          flush=True)
    # Calibration and scoring are outside the budget (and reported). The calibrated step times are those
    # of untrained models, whose self-supervised losses run slower than later on (TeFlow: 1.45 s/step
    # calibrated, 1.17 s/step over a run), so the training ends early rather than late.
    steps = args.steps or max(min_steps, int(args.minutes * 60.0 * budget_share / sum(step_s.values())))
    print(f"[calibrate] s/step {json.dumps({k: round(v, 2) for k, v in step_s.items()})} → {steps} steps each",
          flush=True)
    training = {}
    for name in names:
        cap = 2.0 * steps * step_s[name] + 60  # a loaded machine may slow a run: cap it, keep the schedule
        res = run_child_fn(["--child-train", name, "--child-steps", str(steps), "--child-seconds", str(cap)], args,
                           timeout=cap + 300)
        training[name] = res
        if res:
            print(f"[{name}] {res['steps']} steps in {res['train_s']:.0f} s ({res['step_s_mean']:.2f} s/step), "
                  f"peak RSS {res['peak_rss_mib']:.0f} MiB, last loss {res['final_loss']:.4f}", flush=True)

    frames, results = {}, {}
    for name in [None, *(n for n in names if training.get(n))]:
        t = time.time()
        frames[name] = score_frames(out, name, args.eval_frames)
        results[name or "ego_motion"] = summarise(*frames[name], time.time() - t)
    for name, r in results.items():
        d = r["dynamic"]
        print(f"[eval] {name:{name_width}s} three-way {r['threeway_mean']:.4f} m  dynamic mean {r['dynamic_mean']:.4f}  "
              f"CAR {d['CAR']:.3f} OTHER {d['OTHER_VEHICLES']:.3f} PED {d['PEDESTRIAN']:.3f} "
              f"VRU {d['WHEELED_VRU']:.3f}  ({r['frames']} frames)", flush=True)
        if len(r["dynamic_mean_per_log"]) > 1:
            per = " ".join(f"{v:.3f}" for v in r["dynamic_mean_per_log"].values())
            print(f"[eval] {'':{name_width}s} dynamic mean per held-out log: {per}", flush=True)
    for a, b in comparisons:
        if a in frames and b in frames:
            ratio = results[b]["dynamic_mean"] / results[a]["dynamic_mean"] - 1.0
            lo, hi = paired_bootstrap(frames[a][0], frames[b][0])
            results[b][f"vs_{a}"] = {"dynamic_mean_change": ratio, "bootstrap_90": [lo, hi]}
            print(f"[eval] {b} vs {a}: Mean Dynamic {100 * ratio:+.1f} % (90 % of frame resamplings "
                  f"{100 * lo:+.1f} … {100 * hi:+.1f} %)", flush=True)
    return steps, training, results


def child(args) -> int:
    out = Path(args.out)
    if args.child_train:
        res = train_variant(args.child_train, out, args.child_steps, args.child_seconds, args.seed, args.override)
    elif args.child_calibrate:
        res = calibrate(args.child_calibrate, out, args.seed, args.override)
    else:
        res = profile_preset(args.child_profile, out, args.profile_steps)
    print("CHILD_RESULT " + json.dumps(res), flush=True)
    return 0


def run_child(extra: list[str], args, timeout: float, script: str = __file__,
              common: list[str] | None = None) -> dict | None:
    """Run ``script`` (this benchmark, or one built on it) in a child process and return the dict it
    prints after ``CHILD_RESULT``; its ``[…]`` lines are passed through. ``common``: the arguments every
    child of that script takes (default: this script's)."""
    if common is None:
        common = ["--profile-steps", str(args.profile_steps), *(["--override", *args.override] if args.override else [])]
    cmd = [sys.executable, script, "--out", args.out, "--seed", str(args.seed), *common, *extra]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    except subprocess.TimeoutExpired:
        print(f"[child] {' '.join(extra)} timed out after {timeout:.0f} s", flush=True)
        return None
    for line in proc.stdout.splitlines():
        if line.startswith("CHILD_RESULT "):
            return json.loads(line[len("CHILD_RESULT "):])
        if line.startswith("["):
            print(line, flush=True)
    print(f"[child] {' '.join(extra)} failed (rc {proc.returncode}):\n{proc.stderr[-2000:]}", flush=True)
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=30.0, help="training budget for the three variants together")
    ap.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "deltaflow_train_synthetic"),
                    help="work folder (simulated and preprocessed logs are cached there)")
    # Many short logs: with 4 logs × 40 sweeps the model overfit (train 0.18 vs held-out 0.42 Mean Dynamic).
    ap.add_argument("--train-logs", type=int, default=32)
    ap.add_argument("--frames-per-log", type=int, default=30, help="sweeps per training log")
    # 8 held-out logs, 160 frames scored: with 2 logs × 40 frames the same two weights measured ΔFlow-5
    # 4.8 % better than ΔFlow-2 where 8 logs said 11.9 % (frame resamplings: 8.4–14.5 %), and single logs
    # ranged from −19.7 % to +11.8 % (issue #36): a pair of logs can show either order.
    ap.add_argument("--heldout-logs", type=int, default=8)
    ap.add_argument("--heldout-frames", type=int, default=40, help="sweeps per held-out log")
    ap.add_argument("--sim-preset", default="av2")
    ap.add_argument("--frames", type=int, nargs="+", default=None,
                    help="instead of the three variants: ΔFlow at each of these frame counts (full loss), e.g. "
                         "--frames 2 3 5 8 — the frame-count curve at equal steps")
    ap.add_argument("--steps", type=int, default=0,
                    help="steps per variant (default: as many as fit in --minutes at the measured speed)")
    ap.add_argument("--eval-frames", type=int, default=160, help="held-out frames scored per variant")
    ap.add_argument("--override", nargs="+", default=[], metavar="KEY=VALUE",
                    help="recipe overrides for every variant (e.g. train.warmup_epochs=0.1 train.lr=0.004); "
                         "the preset's recipe is the default")
    ap.add_argument("--profile-presets", nargs="*", default=["deltaflow-cpu-small"],
                    help="presets whose training step time / peak memory are measured")
    ap.add_argument("--profile-steps", type=int, default=2)
    ap.add_argument("--profile-timeout", type=float, default=600.0, help="seconds per profiled preset")
    ap.add_argument("--child-train", help=argparse.SUPPRESS)
    ap.add_argument("--child-seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--child-profile", help=argparse.SUPPRESS)
    ap.add_argument("--child-steps", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--child-calibrate", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_train or args.child_profile or args.child_calibrate:
        return child(args)

    # One folder per data setting: cached logs are reused only for identical simulation arguments.
    tag = (f"seed{args.seed}-{args.train_logs}x{args.frames_per_log}+{args.heldout_logs}x{args.heldout_frames}"
           f"-{args.sim_preset}")
    out = Path(args.out) / tag
    args.out = str(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    prepare_data(out, args.seed, args.train_logs, args.heldout_logs, args.frames_per_log, args.heldout_frames,
                 args.sim_preset)

    # Every variant trains the same number of steps (a fair comparison of frames and losses); the
    # count is set from measured step times so that all three fit in the budget.
    # 85 % of the budget to training, as when the README's figures of this benchmark were measured
    if args.frames and (min(args.frames) < 2 or len(set(args.frames)) != len(args.frames)):
        ap.error("--frames: distinct frame counts of at least 2, e.g. --frames 2 3 5 8")
    names = [f"frames_deltaflow_{n}f" for n in args.frames] if args.frames else list(VARIANTS)
    comparisons = ([(f"frames_deltaflow_{a}f", f"frames_deltaflow_{b}f") for a, b in zip(args.frames, args.frames[1:])]
                   if args.frames else [("deltaflow_2f", "deltaflow_5f"), ("deltaflow_5f_deflow_loss", "deltaflow_5f")])
    steps, training, results = train_and_score(names, args, out, run_child, min_steps=10, name_width=26,
                                               budget_share=0.85, comparisons=comparisons)

    profiles = []
    for preset in args.profile_presets:
        res = run_child(["--child-profile", preset], args, timeout=args.profile_timeout)
        if res:
            profiles.append(res)
            print(f"[profile] {preset}: {res['step_s']:.2f} s/step at batch {res['batch_size']} "
                  f"(median of {res['steps_timed']}), peak RSS {res['peak_rss_mib']:.0f} MiB, "
                  f"{res['parameters']:,} parameters, {res['device']}", flush=True)

    summary = {name: {k: v for k, v in r.items() if k in ("threeway_mean", "dynamic_mean", "dynamic") or k.startswith("vs_")}
               for name, r in results.items()}
    summary["training"] = training
    summary["profiles"] = profiles
    summary["settings"] = {"seed": args.seed, "minutes": args.minutes, "steps_per_variant": steps, "train_logs": args.train_logs,
                           "heldout_logs": args.heldout_logs, "frames_per_log": args.frames_per_log,
                           "heldout_frames": args.heldout_frames,
                           "eval_frames": args.eval_frames, "preset": PRESET, "recipe_overrides": args.override, "wall_s": time.time() - t_start}
    print(json_line(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
