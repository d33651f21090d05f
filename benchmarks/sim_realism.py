"""How real are the simulated streets? LiDAR odometry on them, their statistics beside real AV2
sweeps, and (``--train``) a model trained on them alone, scored on the real AV2 pair.

    python benchmarks/sim_realism.py [--seeds 0 1 2] [--frames 60] [--train [--steps 600]]

1. **Odometry**: per seed, one simulated log (av2 rig) → KISS-ICP with its defaults for a 100 m
   range (1 m voxels, no deskew; ``deltaflow.data.odometry``) → translation drift (end point,
   first poses aligned) in % of the distance travelled, and the per-frame relative error. Target < 1 %.
2. **Statistics** of simulated and real AV2 sweeps (``../shared/data/av2_sample``), both read back
   from AV2 files by the same code: points per sweep, range histogram, ground fraction (the AV2 map
   rule, |z − h_map| ≤ 0.3 m), per-beam return rate, local planarity (PCA of 12 neighbours).
3. ``--train``: simulate ``--train-logs`` logs, preprocess, train deltaflow-cpu-small (5 frames)
   and its 2-frame variant for ``--steps`` steps each on the CPU (the fixed budget, printed), score
   both and ego-motion flow on the real AV2 pair with ``deltaflow eval`` (official metrics). The
   real pair has no history: the 5-frame model's history frames repeat the pair's first sweep
   (``LogFrames.history_positions``, as at the start of any log).

The last line is one JSON object with every figure.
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
sys.path.insert(0, str(REPO / "benchmarks"))
AV2_SAMPLE = REPO.parent / "shared" / "data" / "av2_sample"
RANGE_EDGES = [0, 5, 10, 20, 30, 50, 75, 100, 250]
REAL_PAIR_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} on {os.cpu_count()} cores"


# --- 1. odometry ------------------------------------------------------------------------------------

def drift(seed: int, frames: int, preset: str) -> dict:
    from deltaflow.data.odometry import odometry_poses
    from deltaflow.sim.presets import get_preset
    from deltaflow.sim.simulate import log_rng, simulate_log
    from own_lidar import relative_errors

    t0 = time.perf_counter()
    log = simulate_log(get_preset(preset), frames, log_rng(seed, 0))
    sim_s = (time.perf_counter() - t0) / frames
    est = odometry_poses([s.points_ego.astype(np.float64) for s in log.sweeps])
    r = relative_errors(est, log.city_SE3_ego)
    return {"seed": seed, "frames": frames, "distance_m": r["distance_m"], "drift_pct": r["drift_pct"],
            "per_frame_mean_pct": r["per_frame_mean_pct"], "per_frame_max_pct": r["per_frame_max_pct"],
            "sim_s_per_sweep": sim_s}


# --- 2. statistics ----------------------------------------------------------------------------------

def sweep_stats(points: np.ndarray, laser: np.ndarray, ground: np.ndarray, rng: np.random.Generator) -> dict:
    from scipy.spatial import cKDTree

    r = np.linalg.norm(points[:, :2], axis=1)
    hist = np.histogram(r, RANGE_EDGES)[0] / max(len(r), 1)
    # Return rate per beam: returns / firings, firings = 360° / the beam's median azimuth step.
    rates = []
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    for b in np.unique(laser):
        a = np.sort(az[laser == b])
        if len(a) < 50:
            rates.append(len(a) / 1800.0)
            continue
        step = np.median(np.diff(a))
        rates.append(len(a) / (360.0 / max(step, 1e-3)))
    # Local planarity of non-ground points within 30 m: (λ2 − λ3) / λ1 of 12 neighbours.
    sel = np.flatnonzero(~ground & (r < 30.0))
    sel = rng.choice(sel, min(len(sel), 3000), replace=False) if len(sel) else sel
    tree = cKDTree(points)
    planar, scatter = [], []
    if len(sel):
        _, nn = tree.query(points[sel], k=12)
        q = points[nn] - points[nn].mean(axis=1, keepdims=True)
        ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", q, q) / 12.0)[:, ::-1]   # λ1 ≥ λ2 ≥ λ3
        ev = np.maximum(ev, 1e-12)
        planar = (ev[:, 1] - ev[:, 2]) / ev[:, 0]
        scatter = ev[:, 2] / ev[:, 0]
    return {"points": int(len(points)), "range_hist": hist.tolist(), "ground_fraction": float(ground.mean()),
            "beam_return_rate_mean": float(np.mean(rates)), "beam_return_rate_p10": float(np.percentile(rates, 10)),
            "planarity_mean": float(np.mean(planar)) if len(planar) else float("nan"),
            "scattering_mean": float(np.mean(scatter)) if len(scatter) else float("nan")}


def log_stats(log_dir: Path, max_sweeps: int, rng: np.random.Generator) -> list[dict]:
    from deltaflow.data.ground.raster import HeightRaster
    from deltaflow.data.av2.log import AV2Log
    from deltaflow.geometry import transform_points

    log = AV2Log(log_dir, allow_missing_annotations=True)
    gmap = HeightRaster.from_av2_map_dir(log_dir / "map", log_dir.name)
    out = []
    stamps = log.lidar_timestamps
    for ts in stamps[:: max(1, len(stamps) // max_sweeps)][:max_sweeps]:
        sw = log.read_sweep(ts)
        city = transform_points(log.city_SE3_ego(ts), sw.points_ego.astype(np.float64))
        out.append(sweep_stats(sw.points_ego.astype(np.float64), sw.laser_number, gmap.ground_mask(city), rng))
    return out


def mean_stats(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if k != "range_hist"]
    m = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    m["range_hist"] = np.mean([r["range_hist"] for r in rows], axis=0).tolist()
    m["sweeps"] = len(rows)
    return m


def statistics(seeds: list[int], frames: int, preset: str, tmp: Path) -> dict:
    from deltaflow.sim import simulate_dataset

    rng = np.random.default_rng(0)
    real = []
    for log_dir in sorted((AV2_SAMPLE / "sensor" / "val").iterdir()):
        real += log_stats(log_dir, 3, rng)
    sim = []
    for seed in seeds:
        out = tmp / f"stats_{seed}"
        simulate_dataset(out, 1, min(frames, 20), seed=seed, preset=preset, progress=False)
        for log_dir in sorted(p for p in out.iterdir() if p.is_dir()):
            sim += log_stats(log_dir, 4, rng)
    return {"real_av2": mean_stats(real), "simulated": mean_stats(sim)}


def print_statistics(st: dict) -> None:
    r, s = st["real_av2"], st["simulated"]
    print(f"\n=== sweep statistics: real AV2 ({r['sweeps']} sweeps of ../shared/data/av2_sample) vs simulated "
          f"({s['sweeps']} sweeps)")
    print(f"    {'':<34} {'real AV2':>10} {'simulated':>10}")
    rows = [("points per sweep", "points", "{:.0f}"), ("ground fraction (map rule)", "ground_fraction", "{:.3f}"),
            ("per-beam return rate, mean", "beam_return_rate_mean", "{:.3f}"),
            ("per-beam return rate, 10th pct", "beam_return_rate_p10", "{:.3f}"),
            ("local planarity (λ2−λ3)/λ1, mean", "planarity_mean", "{:.3f}"),
            ("local scattering λ3/λ1, mean", "scattering_mean", "{:.4f}")]
    for label, key, fmt in rows:
        print(f"    {label:<34} {fmt.format(r[key]):>10} {fmt.format(s[key]):>10}")
    for i in range(len(RANGE_EDGES) - 1):
        label = f"range {RANGE_EDGES[i]}–{RANGE_EDGES[i + 1]} m (share)"
        print(f"    {label:<34} {r['range_hist'][i]:>10.3f} {s['range_hist'][i]:>10.3f}")


# --- 3. synthetic-only training, scored on the real pair --------------------------------------------

def cli(argv: list[str]) -> None:
    from deltaflow.cli.main import main

    print("    $ deltaflow " + " ".join(argv), flush=True)
    if main(argv):
        raise RuntimeError(f"deltaflow {' '.join(argv)} failed")


def train_and_score(out: Path, seed: int, train_logs: int, frames: int, steps: int, preset: str) -> dict:
    from deltaflow.data.preprocess import preprocess_av2

    raw, data, runs, evals = out / "raw", out / "h5", out / "runs", out / "eval"
    if not (data / "train").is_dir():
        cli(["simulate", str(raw), "--logs", str(train_logs), "--frames", str(frames), "--seed", str(seed),
             "--preset", preset])
        if not preprocess_av2(raw, data / "train", progress=False).ok:
            raise RuntimeError("preprocessing the simulated logs failed")
    real = out / "real_h5"
    if not real.is_dir():
        # The labelled pair's log alone (the sample's other log has one sweep, hence no pair).
        logs = out / "real_raw"
        logs.mkdir(parents=True, exist_ok=True)
        if not (logs / REAL_PAIR_LOG).exists():
            (logs / REAL_PAIR_LOG).symlink_to(AV2_SAMPLE / "sensor" / "val" / REAL_PAIR_LOG, target_is_directory=True)
        if not preprocess_av2(logs, real, progress=False).ok:
            raise RuntimeError("preprocessing the real AV2 sample failed")
    results, budget = {}, {}
    for name, frames_override in (("deltaflow_5f", 5), ("deltaflow_2f", 2)):
        ckpt = runs / name / "checkpoints" / "last.ckpt"
        t0 = time.perf_counter()
        if not ckpt.is_file():
            cli(["train", "--preset", "deltaflow-cpu-small", "--data", str(data), f"model.num_frames={frames_override}",
                 "data.val=null", f"train.output_dir={runs}", f"train.run_name={name}", f"train.max_steps={steps}",
                 "train.max_epochs=1000", "train.accelerator=cpu", "train.devices=1", f"train.seed={seed}",
                 "train.progress_bar=false"])
        budget[name] = {"steps": steps, "train_s": time.perf_counter() - t0}
        results[name] = str(ckpt)
    scores = {}
    for name, source in (("ego_motion", "ego-motion"), *results.items()):
        cli(["eval", str(real), "--model", source, "--index", "flow", "--out", str(evals), "--name", name,
             "--restart", "--no-bucket-table", "--device", "cpu"])
        res = json.loads((evals / f"{name}.json").read_text())
        tw, bk = res["threeway"], res["bucketed"]["dynamic"]
        scores[name] = {"threeway_mean": tw["mean"], "FD": tw["FD"], "FS": tw["FS"], "BS": tw["BS"],
                        "dynamic_mean": bk["mean"], "dynamic": {c: v for c, v in bk.items() if c != "mean"}}
    return {"budget": budget, "train_logs": train_logs, "frames_per_log": frames, "scores": scores}


def print_scores(tr: dict) -> None:
    print(f"\n=== real AV2 pair (7fab2350), models trained on {tr['train_logs']} simulated logs × "
          f"{tr['frames_per_log']} sweeps only; budget per model: "
          + ", ".join(f"{k} {v['steps']} steps ({v['train_s']:.0f} s)" for k, v in tr["budget"].items()))
    print(f"    {'method':<14} {'three-way':>9} {'FD':>7} {'FS':>7} {'BS':>7} {'Mean Dyn':>9}  per class")
    f = lambda v: "n/a" if v is None else f"{v:.3f}"   # noqa: E731
    for name, s in tr["scores"].items():
        per = ", ".join(f"{k} {f(v)}" for k, v in (s["dynamic"] or {}).items())
        print(f"    {name:<14} {f(s['threeway_mean']):>9} {f(s['FD']):>7} {f(s['FS']):>7} {f(s['BS']):>7} "
              f"{f(s['dynamic_mean']):>9}  {per}")
    print("    targets: three-way below ego-motion's, Mean Dynamic < 0.7")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=60, help="sweeps per odometry log (default 60 = 6 s)")
    ap.add_argument("--preset", default="av2", help="simulator rig (default av2)")
    ap.add_argument("--train", action="store_true", help="also train on simulated logs and score on the real pair")
    ap.add_argument("--train-logs", type=int, default=6)
    ap.add_argument("--train-frames", type=int, default=40)
    ap.add_argument("--steps", type=int, default=600, help="optimiser steps per model (the fixed budget)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one); resumable")
    ap.add_argument("--skip-odometry", action="store_true")
    args = ap.parse_args()
    if not AV2_SAMPLE.is_dir():
        print(f"needs the real AV2 sample at {AV2_SAMPLE}", file=sys.stderr)
        return 2
    print(f"sim_realism: seeds {args.seeds}, {args.frames} sweeps per odometry log, rig {args.preset}; {load()}")
    result: dict = {"load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp_s:
        out = args.out or Path(tmp_s)
        out.mkdir(parents=True, exist_ok=True)
        if not args.skip_odometry:
            print("\n=== KISS-ICP (1 m voxels, 100 m range, no deskew) on simulated logs; target drift < 1 %")
            rows = []
            for seed in args.seeds:
                d = drift(seed, args.frames, args.preset)
                rows.append(d)
                print(f"    seed {seed}: {d['distance_m']:.1f} m travelled, drift {d['drift_pct']:.2f} %, per-frame "
                      f"error mean {d['per_frame_mean_pct']:.2f} % (max {d['per_frame_max_pct']:.2f} %); "
                      f"simulation {d['sim_s_per_sweep']:.3f} s/sweep", flush=True)
            result["odometry"] = rows
        st = statistics(args.seeds, args.frames, args.preset, out)
        print_statistics(st)
        result["statistics"] = st
        if args.train:
            tr = train_and_score(out / "train", args.seeds[0], args.train_logs, args.train_frames, args.steps, args.preset)
            print_scores(tr)
            result["train"] = tr
    result["load_after"] = os.getloadavg()
    print(f"\n{load()}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
