"""Every method's CPU time per frame on the real AV2 pair (the README's model table), and for the training-free
ones their official three-way EPE beside ego-motion flow.

    python benchmarks/method_table.py [--models …] [--threads 2]

The pair is ../shared/data/av2_sample's ``reference_frame.npz`` (the official pipeline's arrays: about 100k
points per sweep, ground and eval mask included); a model of more than two frames gets the oldest frame
repeated, as a log's first frames are. Each model runs with its preset's own settings on the whole sweep
(ground points get ego flow), one process, the thread count given: a learned model once to warm up, then
timed (its preset's random initialisation: the time, not the accuracy, is what a preset says); a
training-free one once, timed and scored. The load average is printed beside the figures, since this host is
shared. Issue #35's budgets: FastNSF ≤ 60 s per frame.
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
SHARED = Path(os.environ.get("DELTAFLOW_SHARED", REPO.parent / "shared"))


def main() -> int:
    import torch

    import deltaflow
    from deltaflow.metrics import SceneFlowEvaluator

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["deltaflow-av2-leaderboard", "deltaflow-cpu-small", "flow4d-local",
                                                    "deflow-local", "deflowpp-local", "fastflow3d-local", "ssf",
                                                    "fastnsf-fast", "fastnsf", "nsfp", "icp-flow-fast",
                                                    "icp-flow"])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ref = dict(np.load(SHARED / "data" / "av2_sample" / "reference_frame.npz"))
    frames, poses = [ref["pc0"], ref["pc1"]], [ref["city_SE3_ego0"], ref["city_SE3_ego1"]]
    grounds = [ref["is_ground0"], ref["is_ground1"]]
    print(f"real AV2 pair: {len(ref['pc0'])} / {len(ref['pc1'])} points, {args.threads} threads")
    rows = {}
    import warnings

    for name in ["ego-motion"] + args.models:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # "random initialisation" of a learned preset: known here
            model = deltaflow.load(name, device="cpu")
        if hasattr(model.config, "progress"):
            model.config.progress = False
        n = model.num_frames
        f_in, p_in, g_in = ([frames[0]] * (n - 1) + frames[1:], [poses[0]] * (n - 1) + poses[1:],
                            [grounds[0]] * (n - 1) + grounds[1:])
        learned = any(p.requires_grad for p in model.parameters())
        if learned:
            model.predict(f_in, p_in, g_in)     # warm-up
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
        t = time.perf_counter()
        flow = model.predict(f_in, p_in, g_in)
        seconds = time.perf_counter() - t
        ev = SceneFlowEvaluator(metrics=("threeway",))
        ev.add_frame(ref["pc0"], flow, ref["gt_flow"], ref["ego_motion_f64"], ref["category_index"], ref["is_valid"],
                     ref["eval_mask"])
        tw = ev.compute()["threeway"]
        report = getattr(model, "last_report", None) or [{}]
        rows[name] = {"seconds": seconds, "frames": n, "learned": learned, "threeway": tw["mean"], "FD": tw["FD"], "FS": tw["FS"], "BS": tw["BS"],
                      "iterations": report[0].get("iterations"), "load": load}
        r = rows[name]
        print(f"  {name:26s} {n} frames {seconds:7.2f} s  three-way {r['threeway']:.4f} (FD {r['FD']:.4f} FS {r['FS']:.4f} "
              f"BS {r['BS']:.4f})  iterations {r['iterations']}  load {load}", flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
