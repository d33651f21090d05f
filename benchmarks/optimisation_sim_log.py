"""The training-free methods on a simulated log (issue #35): official three-way EPE and Mean Dynamic beside
ego-motion flow, and seconds per frame.

    python benchmarks/optimisation_sim_log.py [--models ego-motion icp-flow-fast fastnsf …] [--frames 4]
                                              [--seed 500] [--threads 1] [--out DIR]

One log of the AV2 rig (``simulate_dataset`` with the pretraining's domain randomisation, 40 sweeps, seed
``--seed``; the held-out log of ``benchmarks/pretrain.py``'s AV2 rig at the default seed), preprocessed with the
AV2 pipeline and scored on its first ``--frames`` evaluation frames (every 5th labelled sweep) with each
preset's own settings. The load average is printed beside the figures, since this host is shared.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    import torch

    import deltaflow
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.metrics import evaluate_logs
    from deltaflow.sim import simulate_dataset
    from deltaflow.sim.randomise import DomainRandomisation

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["ego-motion", "icp-flow-fast", "icp-flow", "fastnsf-fast",
                                                    "fastnsf"])
    ap.add_argument("--frames", type=int, default=4, help="evaluation frames scored (every 5th sweep)")
    ap.add_argument("--seed", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        if not (out / "h5").is_dir():
            simulate_dataset(out / "raw", num_logs=1, num_frames=40, seed=args.seed, preset="av2",
                             randomise=DomainRandomisation(), progress=False)
            s = preprocess_av2(out / "raw", out / "h5", workers=1, progress=False, write_index=False, trust_poses=True)
            if not s.ok:
                raise RuntimeError(f"preprocessing failed: {s}")
        res = {}
        for name in args.models:
            model = deltaflow.load(name, device="cpu")
            if hasattr(model.config, "progress"):
                model.config.progress = False
            t = time.perf_counter()
            r = evaluate_logs(out / "h5", model=model, index="eval", limit=args.frames)
            sec = (time.perf_counter() - t) / args.frames
            load = " ".join(f"{x:.2f}" for x in os.getloadavg())
            res[name] = {"threeway": r["threeway"]["mean"], "FD": r["threeway"]["FD"], "FS": r["threeway"]["FS"],
                         "BS": r["threeway"]["BS"], "dynamic_mean": r["bucketed"]["dynamic"]["mean"],
                         "seconds_per_frame": sec, "load": load}
            print(f"  {name:16s} three-way {res[name]['threeway']:.4f} (FD {res[name]['FD']:.4f} FS "
                  f"{res[name]['FS']:.4f} BS {res[name]['BS']:.4f})  Mean Dynamic {res[name]['dynamic_mean']:.3f}  "
                  f"{sec:7.1f} s/frame  load {load}", flush=True)
    print(json.dumps({"frames": args.frames, "seed": args.seed, "threads": args.threads, "results": res}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
