"""Waymo end to end: simulated segment → official parse (.venv-waymo) → our preprocess → errors and speed.

For each scene variant (``straight``: agents on straight lines at constant speed, where Waymo's backward
label is also the forward motion; ``any``: the simulator's accelerating, turning agents) it prints
the max flow error vs the simulator's analytic flow on valid points (default labels, and
``flow_from="velocity"``), category / valid-mask / ground mismatches, the official parse's point
error, and preprocessing frames per second (one worker, default labels).

    python benchmarks/waymo_pipeline.py [--frames 10] [--preset waymo] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from deltaflow.categories import CATEGORY_TO_INDEX  # noqa: E402
from deltaflow.data import schema  # noqa: E402
from deltaflow.data.h5io import open_log  # noqa: E402
from deltaflow.data.waymo.convert import WAYMO_CLASS_TO_AV2, WaymoOptions, convert_segment  # noqa: E402
from deltaflow.geometry import transform_points  # noqa: E402
from deltaflow.sim.presets import get_preset  # noqa: E402
from deltaflow.sim.simulate import render_log  # noqa: E402
from deltaflow.sim.streets import generate_street_scene  # noqa: E402
from deltaflow.sim.waymo_writer import backward_velocity, straight_line_agents, truth_log, waymo_types, write_segment  # noqa: E402

WAYMO_PYTHON = REPO / ".venv-waymo" / "bin" / "python"
JUDGE = REPO / "tests" / "data" / "waymo" / "official_judge.py"


def run(variant: str, frames: int, preset: str, seed: int, tmp: Path) -> dict:
    cfg = get_preset(preset)
    rng = np.random.default_rng(seed)
    scene = generate_street_scene(cfg.scene, frames, rng)
    if variant == "straight":
        scene = straight_line_agents(scene)
    t0 = time.perf_counter()
    log = render_log(scene, cfg.lidar, frames, rng, log_id=f"bench-{variant}")
    t_sim = time.perf_counter() - t0
    out = tmp / variant
    t0 = time.perf_counter()
    path = write_segment(out, log)
    t_write = time.perf_counter() - t0
    truth, _ = truth_log(log)
    types = waymo_types(truth)
    res = {"variant": variant, "frames": frames, "points_per_frame": int(np.mean([len(s.points_ego) for s in truth.sweeps])),
           "simulate_s_per_frame": t_sim / frames, "write_s_per_frame": t_write / frames,
           "file_mb": path.stat().st_size / 1e6}
    official = None
    if WAYMO_PYTHON.is_file():
        npz = tmp / f"{variant}.npz"
        subprocess.run([str(WAYMO_PYTHON), str(JUDGE), str(path), str(npz)], check=True)
        official = dict(np.load(npz))
        res["official_frames_parsed"] = int(official["num_frames"])
        res["official_vs_truth_points_max_m"] = max(float(np.abs(official[f"f{i}_points"] - truth.sweeps[i].points_ego).max())
                                                    for i in range(frames))
        res["official_class_mismatches"] = int(sum((official[f"f{i}_flow_class"].astype(int) !=
                                                    backward_velocity(truth, i, types)[1]).sum() for i in range(frames)))
    h5 = tmp / f"{variant}.h5"
    t0 = time.perf_counter()
    convert_segment(path, h5, maps_dir=out / "maps")
    t_conv = time.perf_counter() - t0
    res["preprocess_frames_per_s_per_worker"] = frames / t_conv
    av2 = {k: CATEGORY_TO_INDEX[v] for k, v in WAYMO_CLASS_TO_AV2.items()}
    worst = {"all": 0.0, "static": 0.0}
    cat_mis = mask_mis = ground_mis = valid_pts = 0
    raster = np.load(out / "maps" / path.stem / "ground_height.npy")
    se2 = json.loads((out / "maps" / path.stem / "se2.json").read_text())
    with open_log(h5) as r:
        for i, ts in enumerate(r.timestamps):
            lidar = r.read(ts, schema.LIDAR)
            world = transform_points(truth.city_SE3_ego[i], lidar.astype(np.float64))
            ij = np.round((world[:, :2] @ np.array(se2["R"]).T + se2["t"]) * se2["s"]).astype(int)
            hgt = raster[ij[:, 1], ij[:, 0]]
            ground_mis += int((r.read(ts, schema.GROUND_MASK) != ((np.abs(world[:, 2] - hgt) <= 0.4) | (world[:, 2] < hgt))).sum())
            if not r.has(ts, schema.FLOW):
                continue
            cls = backward_velocity(truth, i, types)[1]
            obj = truth.sweeps[i].object_id
            agent_type = np.where((obj >= 1) & (obj <= len(types)), types[np.clip(obj - 1, 0, len(types) - 1)], 0)
            expected_valid = (agent_type == 0) | np.isin(obj, truth.sweeps[i + 1].object_id)
            valid = r.read(ts, schema.FLOW_IS_VALID)
            mask_mis += int((valid != expected_valid).sum())
            cat_mis += int((r.read(ts, schema.FLOW_CATEGORY) != np.vectorize(av2.get)(agent_type)).sum())
            err = np.linalg.norm(r.read(ts, schema.FLOW) - truth.analytic_flow(i)["flow"], axis=1)
            worst["all"] = max(worst["all"], float(err[valid].max()))
            worst["static"] = max(worst["static"], float(err[valid & (cls == 0)].max()))
            valid_pts += int(valid.sum())
    # the other label source: frame t's own velocity extrapolated (constant velocity)
    convert_segment(path, tmp / f"{variant}_velocity.h5", WaymoOptions(flow_from="velocity"), maps_dir=out / "maps")
    worst_velocity = 0.0
    with open_log(tmp / f"{variant}_velocity.h5") as r:
        for i, ts in enumerate(r.timestamps[:-1]):
            valid = r.read(ts, schema.FLOW_IS_VALID)
            err = np.linalg.norm(r.read(ts, schema.FLOW) - truth.analytic_flow(i)["flow"], axis=1)
            worst_velocity = max(worst_velocity, float(err[valid].max()))
    res["flow_from_velocity_max_flow_error_valid_m"] = worst_velocity
    res.update({"max_flow_error_valid_m": worst["all"], "max_flow_error_static_valid_m": worst["static"],
                "valid_points": valid_pts, "category_mismatches": cat_mis, "valid_mask_mismatches": mask_mis,
                "ground_mask_mismatches_vs_reference_rule": ground_mis})
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--preset", default="waymo")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not WAYMO_PYTHON.is_file():
        print(f"note: {WAYMO_PYTHON} absent (setup.sh builds it): no official parse")
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("straight", "any"):
            res = run(variant, args.frames, args.preset, args.seed, Path(tmp))
            print(json.dumps(res, indent=1))
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
