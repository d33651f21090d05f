"""Why do history frames help ΔFlow less on simulated streets? Measurements behind issue #36.

    python benchmarks/multiframe_diagnosis.py motion  [--sim RAW_DIR ...]     # object motion: sim vs real AV2
    python benchmarks/multiframe_diagnosis.py static  --h5 H5_DIR             # residual of moved history frames
    python benchmarks/multiframe_diagnosis.py curve   --out DIR [--steps N]   # learning curves, 5 vs 2 frames
    python benchmarks/multiframe_diagnosis.py compare --out DIR --weights A B # the same frames, bootstrapped

``motion``: how well the displacement of a moving object n frames back predicts its displacement now
(what the history tells the network), from the annotation boxes in the city frame, per meta-class, for the
real Argoverse 2 logs in ``../shared/data/av2_sample`` and for simulated logs (AV2 layout). For each
track box centre c_k at sweep k (moving: speed ≥ 0.5 m/s), v_k = c_{k+1} − c_k, and the error of
predicting v_k by v_{k−n} is ‖v_k − v_{k−n}‖ (metres per frame), n = 1, 2, 3. Also the share of moving
tracks that change speed by more than 1 m/s within 0.4 s and the heading rate.

``static``: on preprocessed logs, the static non-ground points of frame t − n moved into frame t with the
poses (as the model does): their distance to the nearest point of frame t, median and 90th percentile,
for n = 1…4. Pose errors (or body motion the poses miss) grow with n; scan pattern differences
grow with the ego's travel, so the figures are read against a simulated control without body motion
or road relief (``--control``).

``curve``: deltaflow-cpu-small at 5 and 2 frames trained for the same steps (cosine over all of them),
weights saved at a few points on the way, each scored on the held-out logs (Mean Dynamic, per class).

``compare``: two weights under DIR scored on the same held-out frames, B / A − 1 of Mean Dynamic with a
paired bootstrap over the frames and per held-out log (how much the held-out set decides).

DIR is a work folder of ``benchmarks/train_synthetic.py`` (``h5/train``, ``h5/heldout``, weights ``*.pt``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

REAL_AV2 = REPO.parent / "shared" / "data" / "av2_sample" / "sensor" / "val"
MOVING_MPS = 0.5
FRAME_S = 0.1


# --- object motion ---------------------------------------------------------------------------------
def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def track_motion(log_dir: Path) -> list[dict]:
    """Per moving track of one AV2-layout log: its meta-class and (K, 3) city-frame centres at
    consecutive sweeps, with their yaw."""
    import pyarrow.feather as feather

    from deltaflow.categories import CATEGORY_TO_INDEX, META_CLASSES, meta_class_lookup

    ann = feather.read_table(log_dir / "annotations.feather").to_pandas()
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather").to_pandas().set_index("timestamp_ns")
    times = np.sort(ann.timestamp_ns.unique())
    meta = meta_class_lookup(None)
    out = []
    for _, tr in ann.groupby("track_uuid"):
        tr = tr.sort_values("timestamp_ns")
        cls = meta[CATEGORY_TO_INDEX.get(tr.category.iloc[0], 0)]
        if cls <= 0 or len(tr) < 5:
            continue
        # consecutive sweeps only: split a track where it skips a sweep
        k = np.searchsorted(times, tr.timestamp_ns.to_numpy())
        p = poses.loc[tr.timestamp_ns.to_numpy()]
        R = _quat_to_rot(p[["qw", "qx", "qy", "qz"]].to_numpy())
        t = p[["tx_m", "ty_m", "tz_m"]].to_numpy()
        c_ego = tr[["tx_m", "ty_m", "tz_m"]].to_numpy()
        c = np.einsum("nij,nj->ni", R, c_ego) + t
        Rb = R @ _quat_to_rot(tr[["qw", "qx", "qy", "qz"]].to_numpy())
        yaw = np.unwrap(np.arctan2(Rb[:, 1, 0], Rb[:, 0, 0]))
        for run in np.split(np.arange(len(k)), np.flatnonzero(np.diff(k) != 1) + 1):
            if len(run) >= 5:
                out.append({"cls": META_CLASSES[cls], "c": c[run], "yaw": yaw[run]})
    return out


def motion_stats(tracks: list[dict]) -> dict:
    """Per meta-class: how far the displacement n frames back is from the displacement now."""
    by: dict[str, dict[str, list]] = {}
    for tr in tracks:
        v = np.diff(tr["c"][:, :2], axis=0)                   # metres per frame
        speed = np.linalg.norm(v, axis=1) / FRAME_S
        moving = speed >= MOVING_MPS
        d = by.setdefault(tr["cls"], {"err1": [], "err2": [], "err3": [], "speed": [], "yaw_rate": [],
                                      "dv04": [], "tracks": []})
        d["tracks"].append(int(moving.any()))
        for n in (1, 2, 3):
            if len(v) > n:
                m = moving[n:] & moving[:-n]
                d[f"err{n}"].extend(np.linalg.norm(v[n:] - v[:-n], axis=1)[m].tolist())
        d["speed"].extend(speed[moving].tolist())
        yr = np.abs(np.diff(tr["yaw"])) / FRAME_S
        d["yaw_rate"].extend(yr[moving].tolist())
        if len(speed) > 4:
            m4 = moving[4:] | moving[:-4]
            d["dv04"].extend((np.abs(speed[4:] - speed[:-4]) > 1.0)[m4].tolist())
    res = {}
    for cls, d in sorted(by.items()):
        if not d["speed"]:
            continue
        res[cls] = {"moving_tracks": int(sum(d["tracks"])), "samples": len(d["err1"]),
                    "speed_mps": float(np.median(d["speed"])),
                    **{f"err{n}_med_m": float(np.median(d[f"err{n}"])) if d[f"err{n}"] else float("nan")
                       for n in (1, 2, 3)},
                    **{f"err{n}_rel": (float(np.median(d[f"err{n}"]) / (np.median(d["speed"]) * FRAME_S))
                                       if d[f"err{n}"] else float("nan")) for n in (1, 2, 3)},
                    "yaw_rate_p90_dps": float(np.degrees(np.percentile(d["yaw_rate"], 90))),
                    "dv_gt_1mps_in_0.4s": float(np.mean(d["dv04"])) if d["dv04"] else float("nan")}
    return res


def run_motion(args) -> dict:
    real = [d for d in sorted(REAL_AV2.glob("*")) if (d / "annotations.feather").exists()]
    out = {"real_av2": motion_stats([t for d in real for t in track_motion(d)])}
    for i, sim in enumerate(args.sim or []):
        logs = [d for d in sorted(Path(sim).glob("*")) if (d / "annotations.feather").exists()]
        out[f"sim{i}:{Path(sim).name}"] = motion_stats([t for d in logs for t in track_motion(d)])
    print(f"{'set':22s} {'class':15s} {'tracks':>6s} {'v m/s':>6s} " + " ".join(f"{'err' + str(n):>7s}" for n in (1, 2, 3))
          + "  " + " ".join(f"{'rel' + str(n):>5s}" for n in (1, 2, 3)) + f" {'yaw90°/s':>8s} {'Δv>1':>5s}")
    for name, res in out.items():
        for cls, r in res.items():
            print(f"{name[:22]:22s} {cls:15s} {r['moving_tracks']:6d} {r['speed_mps']:6.2f} "
                  + " ".join(f"{r[f'err{n}_med_m']:7.3f}" for n in (1, 2, 3)) + "  "
                  + " ".join(f"{r[f'err{n}_rel']:5.2f}" for n in (1, 2, 3))
                  + f" {r['yaw_rate_p90_dps']:8.1f} {r['dv_gt_1mps_in_0.4s']:5.2f}")
    return out


# --- static residual of moved history frames -------------------------------------------------------
def run_static(args) -> dict:
    from scipy.spatial import cKDTree

    from deltaflow.data import schema
    from deltaflow.data.h5io import LogReader

    out = {}
    for h5dir in args.h5:
        res = {n: [] for n in range(1, 5)}
        for path in sorted(Path(h5dir).glob("*.h5"))[: args.max_logs]:
            with LogReader(path) as r:
                ts = r.timestamps
                for t in range(4, len(ts), args.stride):
                    cur = r.read(ts[t], schema.LIDAR)
                    keep = ~r.read(ts[t], schema.GROUND_MASK).astype(bool)
                    tree = cKDTree(cur[keep])
                    pose_t = r.read(ts[t], schema.POSE)
                    for n in range(1, 5):
                        p = r.read(ts[t - n], schema.LIDAR).astype(np.float64)
                        m = ~r.read(ts[t - n], schema.GROUND_MASK).astype(bool)
                        if r.has(ts[t - n], schema.FLOW_CATEGORY):
                            m &= r.read(ts[t - n], schema.FLOW_CATEGORY) == 0
                        T = np.linalg.inv(pose_t) @ r.read(ts[t - n], schema.POSE)
                        q = p[m] @ T[:3, :3].T + T[:3, 3]
                        near = np.linalg.norm(q[:, :2], axis=1) < 35.0
                        dist, _ = tree.query(q[near], k=1)
                        res[n].append(dist)
        out[str(h5dir)] = {n: {"median_m": float(np.median(np.concatenate(v))),
                               "p90_m": float(np.percentile(np.concatenate(v), 90))} for n, v in res.items() if v}
    for name, r in out.items():
        print(f"[static] {name}: " + "  ".join(f"n={n}: med {v['median_m']:.3f} p90 {v['p90_m']:.3f}"
                                              for n, v in r.items()))
    return out


# --- learning curves --------------------------------------------------------------------------------
CURVE_VARIANTS = ("deltaflow_5f", "deltaflow_2f")   # train_synthetic.py's variants of the same names


def snapshots(steps, save):
    """A Lightning callback that calls ``save(step, module)`` at each of the given global steps (a learning
    curve from one run). Built here so that importing this script does not import Lightning."""
    import lightning as L

    class Snapshots(L.Callback):
        def __init__(self):
            self.pending = set(steps)

        def on_train_batch_end(self, trainer, pl_module, *args):
            if trainer.global_step in self.pending:
                save(trainer.global_step, pl_module)
                self.pending.discard(trainer.global_step)

    return Snapshots()


def curve_child(args) -> dict:
    """One variant trained ``--steps`` steps (in a child process: its memory and threads are its own)."""
    import torch
    import train_synthetic as ts

    from deltaflow.train.datamodule import SceneFlowDataModule
    from deltaflow.train.run import train

    out, name = Path(args.out), args.child
    extra = [f"train.max_steps={args.steps}", *args.override]
    cfg = ts.run_config(ts.variant_overrides(name) + ["data.val=null", f"train.seed={args.seed}",
                                                f"train.output_dir={out / 'curve_runs'}", f"train.run_name={name}",
                                                "train.progress_bar=false", "train.max_epochs=1000", *extra])
    (out / "curve").mkdir(exist_ok=True)

    def save(step, module):
        torch.save({"config": cfg.to_dict(), "state_dict": module.model.state_dict()},
                   out / "curve" / f"{args.tag}{name}@{step}.pt")

    points = sorted({int(round(args.steps * f)) for f in args.points})
    dm = SceneFlowDataModule(cfg.data, out / "h5", cfg.model_config_obj().num_frames, seed=args.seed)
    dm.setup("fit")
    t = time.time()
    trainer, _ = train(cfg, out / "h5", datamodule=dm, extra_callbacks=[snapshots(points, save)],
                       enable_model_summary=False)
    return {"variant": name, "steps": int(trainer.global_step), "train_s": time.time() - t, "points": points}


def run_curve(args) -> dict:
    import subprocess

    import train_synthetic as ts

    out = Path(args.out)
    res = {"settings": {"steps": args.steps, "override": args.override, "seed": args.seed}, "train": {}, "eval": {}}
    for name in args.variants:
        cmd = [sys.executable, __file__, "curve", "--out", str(out), "--child", name, "--steps", str(args.steps),
               "--seed", str(args.seed), "--tag", args.tag, "--points", *map(str, args.points),
               "--override", *args.override]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        line = [x for x in proc.stdout.splitlines() if x.startswith("CHILD_RESULT ")]
        if not line:
            print(f"[curve] {name} failed:\n{proc.stderr[-2000:]}", flush=True)
            continue
        tr = json.loads(line[0][len("CHILD_RESULT "):])
        res["train"][name] = tr
        print(f"[curve] {name}: {tr['steps']} steps in {tr['train_s']:.0f} s", flush=True)
        for step in tr["points"]:
            r = ts.evaluate(out, f"curve/{args.tag}{name}@{step}", args.eval_frames)
            res["eval"][f"{name}@{step}"] = r
            d = r["dynamic"]
            print(f"[curve] {name:14s} step {step:5d}: three-way {r['threeway_mean']:.4f}  dynamic mean "
                  f"{r['dynamic_mean']:.4f}  CAR {d['CAR']:.3f} OTHER {d['OTHER_VEHICLES']:.3f} "
                  f"PED {d['PEDESTRIAN']:.3f} VRU {d['WHEELED_VRU']:.3f}", flush=True)
    return res


# --- how much the held-out set decides -------------------------------------------------------------
def run_compare(args) -> dict:
    """Mean Dynamic of weights A and B on the same held-out frames, a paired bootstrap over the frames,
    and B / A − 1 per held-out log: how far the set alone can move the comparison."""
    import train_synthetic as ts

    out = Path(args.out)
    a, b = args.weights
    ev_a, logs = ts.score_frames(out, a, args.eval_frames)
    ev_b, _ = ts.score_frames(out, b, args.eval_frames)
    ratio = ts.dynamic_mean(ev_b) / ts.dynamic_mean(ev_a) - 1.0
    lo, hi = ts.paired_bootstrap(ev_a, ev_b, rounds=args.bootstrap)
    per_log = {}
    for lg in sorted(set(logs)):
        sel = [i for i, g in enumerate(logs) if g == lg]
        per_log[lg] = ts.dynamic_mean([ev_b[i] for i in sel]) / ts.dynamic_mean([ev_a[i] for i in sel]) - 1.0
    res = {"A": a, "B": b, "frames": len(ev_a), "dynamic_A": ts.dynamic_mean(ev_a), "dynamic_B": ts.dynamic_mean(ev_b),
           "B_over_A_minus_1": ratio, "bootstrap_90": [lo, hi], "per_log": per_log}
    print(f"[compare] {b} vs {a} on {len(ev_a)} frames: Mean Dynamic {res['dynamic_B']:.4f} vs {res['dynamic_A']:.4f} "
          f"({100 * ratio:+.1f} %), frame bootstrap 90 % [{100 * lo:+.1f}, {100 * hi:+.1f}] %, per log "
          + " ".join(f"{100 * v:+.1f} %" for v in per_log.values()), flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("part", choices=("motion", "static", "curve", "compare"))
    ap.add_argument("--weights", nargs=2, metavar=("A", "B"), help="weights under --out to compare (compare)")
    ap.add_argument("--bootstrap", type=int, default=1000)
    ap.add_argument("--out", help="the train_synthetic work folder of one seed (h5/train, h5/heldout) (curve)")
    ap.add_argument("--steps", type=int, default=1800)
    ap.add_argument("--points", type=float, nargs="*", default=[0.25, 0.5, 0.75, 1.0],
                    help="where on the way weights are scored, as shares of --steps")
    ap.add_argument("--variants", nargs="*", default=list(CURVE_VARIANTS))
    ap.add_argument("--override", nargs="*", default=[], help="config overrides for every variant (curve)")
    ap.add_argument("--tag", default="", help="prefix of the saved weights (curve)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-frames", type=int, default=160, help="held-out frames scored (curve, compare)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--sim", nargs="*", help="folders of simulated AV2-layout logs (motion)")
    ap.add_argument("--h5", nargs="*", help="folders of preprocessed logs (static)")
    ap.add_argument("--max-logs", type=int, default=4)
    ap.add_argument("--stride", type=int, default=5)
    args = ap.parse_args()
    if args.child:
        print("CHILD_RESULT " + json.dumps(curve_child(args)), flush=True)
        return 0
    t = time.time()
    res = {"motion": run_motion, "static": run_static, "curve": run_curve, "compare": run_compare}[args.part](args)
    print(json.dumps({"part": args.part, "result": res, "wall_s": round(time.time() - t, 1)}, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
