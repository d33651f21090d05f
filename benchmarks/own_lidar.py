"""Own LiDAR, end to end on simulated data: a log as a ROS 2 bag → preprocess with the bag's poses and
with KISS-ICP odometry → a cpu-small ΔFlow trained on other synthetic logs → scores with true vs
odometry poses.

    python benchmarks/own_lidar.py [--seed S] [--frames F] [--train-steps N] [--out DIR]

1. simulates training logs (seed S) and one test log of F sweeps (seed S + 1000), preprocesses them with
   the AV2 pipeline (the test log's labels are the judge);
2. writes the test log as two ROS 2 bags (deltaflow/sim/rosbag_writer.py): PointCloud2 in base_link, one
   with an /odom topic, one without;
3. ``deltaflow preprocess rosbag`` of each: --pose-topic /odom, and --odometry kiss-icp;
4. KISS-ICP's relative translation error per frame against the simulator's poses (|Δt_est − Δt_true| /
   |Δt_true|) and its drift (end-point error / distance travelled); target < 1 %;
5. trains deltaflow-cpu-small (N steps) on the training logs, predicts both bag logs
   (``deltaflow predict DATA``) and scores them against the test log's labels (three-way EPE, Mean
   Dynamic normalized EPE); target: Mean Dynamic with odometry poses within 10 % of true poses.
Prints the tables and, last, one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def simulate(out: Path, seed: int, frames: int, train_logs: int) -> tuple[Path, Path]:
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.sim import simulate_dataset

    for split, n, s, f in (("train", train_logs, seed, 30), ("test", 1, seed + 1000, frames)):
        raw = out / "raw" / split
        simulate_dataset(raw, num_logs=n, num_frames=f, seed=s, preset="av2", progress=False)
        if not preprocess_av2(raw, out / "h5" / split, progress=False).ok:
            raise RuntimeError(f"preprocessing {raw} failed")
    return out / "h5" / "train", next((out / "h5" / "test").glob("*.h5"))


def relative_errors(est: np.ndarray, true: np.ndarray) -> dict:
    """Per-frame relative translation error and the end-point drift of ``est`` against ``true`` poses."""
    err = []
    for i in range(len(true) - 1):
        dt_true = np.linalg.inv(true[i]) @ true[i + 1]
        dt_est = np.linalg.inv(est[i]) @ est[i + 1]
        moved = np.linalg.norm(dt_true[:3, 3])
        if moved > 1e-3:
            err.append(float(np.linalg.norm(dt_est[:3, 3] - dt_true[:3, 3]) / moved))
    # align the first poses (odometry starts at the identity), then the end point
    aligned = true[0] @ np.linalg.inv(est[0]) @ est[-1]
    distance = float(np.linalg.norm(np.diff(true[:, :3, 3], axis=0), axis=1).sum())
    return {"per_frame_mean_pct": 100 * float(np.mean(err)), "per_frame_max_pct": 100 * float(np.max(err)),
            "drift_pct": 100 * float(np.linalg.norm(aligned[:3, 3] - true[-1, :3, 3]) / max(distance, 1e-9)),
            "distance_m": distance}


def poses_of(log: Path) -> tuple[list[int], np.ndarray]:
    from deltaflow.data import schema
    from deltaflow.data.h5io import open_log

    with open_log(log) as r:
        return list(r.timestamps), np.stack([r.read(t, schema.POSE).astype(np.float64) for t in r.timestamps])


def score(flows_path: Path, labelled_log: Path) -> dict:
    """Three-way and Mean Dynamic of the flows against the labelled log (same sweeps, same points)."""
    import h5py

    from deltaflow.data import schema
    from deltaflow.data.h5io import open_log
    from deltaflow.metrics import SceneFlowEvaluator

    ev = SceneFlowEvaluator()
    with open_log(labelled_log) as r, h5py.File(flows_path, "r") as flows:
        group = flows[next(iter(flows))]
        for t in r.timestamps:
            if str(t) not in group or not r.has(t, schema.FLOW):
                continue
            pts = r.read(t, schema.LIDAR)
            mask = ~r.read(t, schema.GROUND_MASK).astype(bool)
            ev.add_frame(pts, group[str(t)]["flow"][()], r.read(t, schema.FLOW), r.read(t, schema.EGO_MOTION),
                         r.read(t, schema.FLOW_CATEGORY), r.read(t, schema.FLOW_IS_VALID).astype(bool), mask)
    res = ev.compute()
    return {"three_way": float(res["threeway"]["mean"]), "mean_dynamic": float(res["bucketed"]["dynamic"]["mean"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated world")
    ap.add_argument("--frames", type=int, default=40, help="sweeps of the test log")
    ap.add_argument("--train-logs", type=int, default=2, help="simulated training logs (30 sweeps each)")
    ap.add_argument("--train-steps", type=int, default=300, help="optimiser steps of the cpu-small ΔFlow")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--model", type=Path, default=None,
                    help="score this checkpoint instead of training one (e.g. sim_realism.py's cpu-small ΔFlow)")
    args = ap.parse_args()
    import tempfile

    import torch

    from deltaflow.data.rosbag import preprocess_rosbag
    from deltaflow.inference.sequence import predict_logs
    from deltaflow.sim.rosbag_writer import LIDAR_TOPIC, ODOM_TOPIC, write_log_as_bag
    from deltaflow.train.config import load_run_config
    from deltaflow.train.run import train

    out = args.out or Path(tempfile.mkdtemp(prefix="own_lidar_"))
    t0 = time.time()
    print(f"load average {os.getloadavg()[0]:.2f}; work folder {out}")
    train_dir, test_log = simulate(out, args.seed, args.frames, args.train_logs)
    stamps, true_poses = poses_of(test_log)
    logs = {}
    for name, odometry in (("true poses", True), ("KISS-ICP", False)):
        bag = out / "bags" / name.replace(" ", "_")
        bag.parent.mkdir(parents=True, exist_ok=True)
        write_log_as_bag(test_log, bag, odometry=odometry)
        logs[name] = out / "bag_logs" / name.replace(" ", "_") / "log.h5"
        preprocess_rosbag(bag, logs[name], LIDAR_TOPIC, pose_topic=ODOM_TOPIC if odometry else None,
                          odometry=None if odometry else "kiss-icp", progress=False)
    odo_stamps, odo_poses = poses_of(logs["KISS-ICP"])
    assert odo_stamps == stamps
    odo = relative_errors(odo_poses, true_poses)
    print(f"KISS-ICP on the test log ({len(stamps)} sweeps, {odo['distance_m']:.1f} m): relative translation error "
          f"per frame {odo['per_frame_mean_pct']:.2f} % mean, {odo['per_frame_max_pct']:.2f} % max; drift "
          f"{odo['drift_pct']:.2f} % of the distance (target < 1 %)")

    t = time.time()
    if args.model is not None:
        import deltaflow

        model, steps, trained_on = deltaflow.load(args.model).eval(), None, f"checkpoint {args.model}"
    else:
        cfg = load_run_config("deltaflow-cpu-small", [f"train.max_steps={args.train_steps}", "data.val=null",
                                                      f"train.output_dir={out / 'runs'}", "train.run_name=own_lidar",
                                                      "train.progress_bar=false", "train.max_epochs=1000",
                                                      f"train.seed={args.seed}"])
        trainer, module = train(cfg, train_dir.parent, enable_model_summary=False)
        model, steps = module.model.eval(), int(trainer.global_step)
        trained_on = f"{steps} steps on {args.train_logs} synthetic logs"
    train_s = time.time() - t
    rows = {}
    for name, log in logs.items():
        flows = out / "flows" / f"{name.replace(' ', '_')}.h5"
        predict_logs(model, log.parent, flows, progress=False)
        rows[name] = score(flows, test_log)
    ratio = rows["KISS-ICP"]["mean_dynamic"] / rows["true poses"]["mean_dynamic"]
    print(f"cpu-small ΔFlow, {trained_on} ({train_s:.0f} s), scored on the test log's labels:")
    print(f"{'poses':<12} {'three-way m':>12} {'Mean Dynamic':>13}")
    for name, r in rows.items():
        print(f"{name:<12} {r['three_way']:>12.4f} {r['mean_dynamic']:>13.4f}")
    print(f"Mean Dynamic with odometry / with true poses: {ratio:.3f} (target ≤ 1.10); total {time.time() - t0:.0f} s, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(json.dumps({"odometry": odo, "scores": rows, "mean_dynamic_ratio": ratio, "steps": steps, "model": trained_on,
                      "threads": torch.get_num_threads()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
