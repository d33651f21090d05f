"""nuScenes end to end: simulated dataroot → nuscenes-devkit read (.venv-nuscenes) → our preprocess →
flow error vs the simulator's analytic flow, category / mask mismatches, preprocessing speed.

Two scenes: ``rigid`` (tests/data/nuscenes/helpers.rigid_street: straight and turning agents and
ego at constant speed and turn rate, where 2 Hz boxes determine the motion between keyframes) and
``street`` (the generator's street with the nuScenes rig: braking, lane changes, crossing
pedestrians; exact only on objects whose motion stays rigid until their next annotation).

    python benchmarks/nuscenes_pipeline.py [--sweeps 41] [--preset av2] [--seed 0]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from deltaflow.data import schema  # noqa: E402
from deltaflow.data.h5io import open_log  # noqa: E402
from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes  # noqa: E402
from deltaflow.sim.nuscenes_writer import render_sweeps, simulate_sweeps, nuscenes_sim_config, write_dataroot  # noqa: E402
from deltaflow.sim.presets import get_preset  # noqa: E402
from tests.data.nuscenes.helpers import DEVKIT_PYTHON, DUMP_SCRIPT, expected_labels, rigid_agents, rigid_street  # noqa: E402


def run(variant: str, sweeps: int, preset: str, seed: int, tmp: Path) -> dict:
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    if variant == "rigid":
        scene, lidar = rigid_street((sweeps - 1) * 0.05)
        log = render_sweeps(scene, lidar, sweeps, rng, "scene-0061")
    else:
        log = simulate_sweeps(nuscenes_sim_config(get_preset(preset)), sweeps, rng, "scene-0061")
    t_sim = time.perf_counter() - t0
    root = write_dataroot(tmp / variant, "v1.0-mini", [log])
    res = {"variant": variant, "sweeps_20hz": sweeps, "points_per_sweep": int(np.mean([len(s.points_ego) for s in log.sweeps])),
           "simulate_s_per_sweep": round(t_sim / sweeps, 3)}
    if DEVKIT_PYTHON.is_file():
        npz = tmp / f"{variant}.npz"
        subprocess.run([str(DEVKIT_PYTHON), str(DUMP_SCRIPT), str(root), "v1.0-mini", str(npz)], check=True)
        d = np.load(npz)
        res["devkit_sweeps_read"] = int(d["scene-0061/num_sweeps"])
        res["devkit_points_max_abs_diff"] = max(float(np.abs(d[f"scene-0061/sd{i}/points"][:3].T - log.points_sensor[i]).max())
                                                for i in range(sweeps))
        res["devkit_keyframe_boxes"] = sum(len(d[f"scene-0061/sd{k}/sensor_boxes/center"]) for k in range(0, sweeps, 10))
    else:
        res["devkit"] = f"skipped: {DEVKIT_PYTHON} missing"
    t0 = time.perf_counter()
    summary = preprocess_nuscenes(root, tmp / f"{variant}_h5", "v1.0-mini", split="train", workers=1, progress=False)
    t_pre = time.perf_counter() - t0
    assert summary.ok, str(summary)
    res["preprocess_frames"] = summary.frames
    res["preprocess_frames_per_s_per_worker"] = round(summary.frames / summary.worker_seconds, 2)
    res["preprocess_wall_s"] = round(t_pre, 2)
    frames = list(range(0, sweeps, 2))
    worst = {"valid": 0.0, "valid_rigid": 0.0}
    cat = mask = n_valid = n_rigid = labelled = 0
    with open_log(tmp / f"{variant}_h5" / "train" / "scene-0061.h5") as r:
        for k, ts in enumerate(r.timestamps):
            if not r.has(ts, schema.FLOW):
                continue
            labelled += 1
            f = r.read_frame(ts)
            want = expected_labels(log, frames, k)
            valid = f[schema.FLOW_IS_VALID]
            err = np.abs(f[schema.FLOW].astype(np.float64) - want["flow"]).max(axis=1)
            rigid = np.isin(want["instance"], [0, *rigid_agents(log, frames[k])])
            worst["valid"] = max(worst["valid"], float(err[valid].max()))
            worst["valid_rigid"] = max(worst["valid_rigid"], float(err[valid & rigid].max()))
            cat += int((f[schema.FLOW_CATEGORY] != want["category"]).sum())
            mask += int((valid != want["valid"]).sum())
            n_valid += int(valid.sum())
            n_rigid += int((valid & rigid).sum())
    res.update({"labelled_keyframes": labelled, "max_flow_err_valid_m": worst["valid"],
                "max_flow_err_valid_rigid_motion_m": worst["valid_rigid"], "valid_points": n_valid,
                "valid_points_rigid_motion": n_rigid, "category_mismatches": cat, "mask_mismatches": mask})
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", type=int, default=41)
    ap.add_argument("--preset", default="av2")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("rigid", "street"):
            res = run(variant, args.sweeps, args.preset, args.seed, Path(tmp))
            print("  ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items()))
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
