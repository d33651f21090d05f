"""Training-free methods on the real AV2 pair: seconds per frame and official three-way EPE, beside ego-motion flow.

    python benchmarks/optimisation_methods.py [--models nsfp fastnsf fastnsf-fast] [--threads 2]

The pair is ../shared/data/av2_sample's ``reference_frame.npz`` (the official pipeline's arrays: about 100k
points per sweep, ground and eval mask included). Each model runs with its preset's own settings on the whole
sweep (ground points get ego flow, as in the references), one process, the thread count given; the load average
is printed beside the figures, since this host is shared. Issue #35's budgets: FastNSF ≤ 60 s per frame.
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
    ap.add_argument("--models", nargs="+", default=["fastnsf-fast", "fastnsf", "nsfp"])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ref = dict(np.load(SHARED / "data" / "av2_sample" / "reference_frame.npz"))
    frames, poses = [ref["pc0"], ref["pc1"]], [ref["city_SE3_ego0"], ref["city_SE3_ego1"]]
    grounds = [ref["is_ground0"], ref["is_ground1"]]
    print(f"real AV2 pair: {len(ref['pc0'])} / {len(ref['pc1'])} points, {args.threads} threads")
    rows = {}
    for name in ["ego-motion"] + args.models:
        model = deltaflow.load(name, device="cpu", **({} if name == "ego-motion" else {"progress": False}))
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
        t = time.perf_counter()
        flow = model.predict(frames, poses, grounds)
        seconds = time.perf_counter() - t
        ev = SceneFlowEvaluator(metrics=("threeway",))
        ev.add_frame(ref["pc0"], flow, ref["gt_flow"], ref["ego_motion_f64"], ref["category_index"], ref["is_valid"],
                     ref["eval_mask"])
        tw = ev.compute()["threeway"]
        report = getattr(model, "last_report", None) or [{}]
        rows[name] = {"seconds": seconds, "threeway": tw["mean"], "FD": tw["FD"], "FS": tw["FS"], "BS": tw["BS"],
                      "iterations": report[0].get("iterations"), "load": load}
        r = rows[name]
        print(f"  {name:14s} {seconds:7.1f} s  three-way {r['threeway']:.4f} (FD {r['FD']:.4f} FS {r['FS']:.4f} "
              f"BS {r['BS']:.4f})  iterations {r['iterations']}  load {load}", flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
