"""A model on real scans, beside ego-motion flow: the bundled weights' acceptance tables (issue #34).

    python benchmarks/bundled_real.py [--model deltaflow-sim] [--model demo_output/runs/demo/checkpoints/last.ckpt]

1. The real AV2 pair (../shared/data/av2_sample, preprocessed with the AV2 pipeline, official labels; the
   sample's one-sweep log is refused with its one-line error, as it should be):
   official three-way EPE (BS, FS, FD) and Mean Dynamic normalized EPE. Targets: three-way ≤ 0.15 m,
   FS ≤ 0.05 m, Mean Dynamic ≤ 0.5.
2. Real OS1-128 scans (../shared/data/real/ouster_os1_128: three 10 Hz scans with poses, needs ouster-sdk):
   mean EPE of the non-ground points within 35 m against the pose-derived ego flow (the scene is
   static); also its 90th percentile and the share of points above 0.10 m. Target: mean ≤ 0.05 m.
3. Real Velodyne scans (../shared/data/real/velodyne_packets: the VLP-16 and VLP-32C bags of raw
   packets, 4–5 scans each, the sensors standing still; needs velodyne-decoder): the same EPE against zero
   flow.
Every model is loaded with its own defaults (``deltaflow.load``). Prints one table per part and, last,
one JSON line; the load average is printed beside them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("DELTAFLOW_SHARED", REPO.parent / "shared"))
AV2 = SHARED / "data" / "av2_sample" / "sensor" / "val"
OUSTER = SHARED / "data" / "real" / "ouster_os1_128"
NEAR_M = 35.0
VELODYNE = (("vlp16", "VLP-16"), ("vlp32", "VLP-32C"))   # the VLS-128 bag has no serialization format: unreadable


def av2_pair(models: dict, out: Path) -> dict:
    from deltaflow.data.preprocess import preprocess_av2
    from deltaflow.metrics import evaluate_logs

    data = out / "av2"
    s = preprocess_av2(AV2, data, progress=False)
    if not s.logs_written and not s.logs_skipped:
        raise RuntimeError(f"{AV2}: no log preprocessed: {s}")
    res = {}
    for name, model in models.items():
        r = evaluate_logs(data, model=model, index="eval")
        t = r["threeway"]
        res[name] = {"threeway": t["mean"], "BS": t["BS"], "FS": t["FS"], "FD": t["FD"],
                     "dynamic_mean": r["bucketed"]["dynamic"]["mean"]}
    return res


def ouster_static(models: dict, out: Path) -> dict | None:
    try:
        import ouster.sdk  # noqa: F401
    except ImportError:
        print("ouster: skipped (pip install 'deltaflow[ouster]')")
        return None
    from deltaflow.data.ouster import preprocess_ouster

    path = out / "ouster" / "os.h5"
    if not path.is_file():
        preprocess_ouster(OUSTER / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap", path,
                          poses_path=OUSTER / "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt", progress=False)
    return static_epe(models, path)


def static_epe(models: dict, path: Path) -> dict:
    """Per model: EPE of the log's non-ground points within NEAR_M against the pose-derived ego flow."""
    from deltaflow.data import schema
    from deltaflow.data.h5io import open_log
    from deltaflow.data.index import build_index
    from deltaflow.geometry import ego_flow, relative_pose
    from deltaflow.inference.sequence import predict_log

    lf = build_index(path).logs[0]
    res = {}
    for name, model in models.items():
        flows = predict_log(model, lf)
        errs = []
        with open_log(path, warn_reference_frame=False) as r:
            for i, ts in enumerate(lf.timestamps[:-1]):
                if ts not in flows:
                    continue
                pts = r.read(ts, schema.LIDAR)[:, :3].astype(np.float64)
                ego = ego_flow(relative_pose(r.read(lf.timestamps[i + 1], schema.POSE), r.read(ts, schema.POSE)), pts)
                keep = ~r.read(ts, schema.GROUND_MASK).astype(bool) & (np.linalg.norm(pts[:, :2], axis=1) <= NEAR_M)
                e = np.linalg.norm(flows[ts][keep] - ego[keep], axis=1)
                errs.append(e[np.isfinite(e)])
        e = np.concatenate(errs)
        res[name] = {"mean_epe": float(e.mean()), "p90": float(np.percentile(e, 90)),
                     "share_over_0.10": float((e > 0.10).mean()), "points": int(len(e)), "pairs": len(errs)}
    return res


def velodyne_static(models: dict, out: Path) -> dict | None:
    """The real Velodyne bags (VLP-16, VLP-32C, VLS-128 standing still: every point's flow is 0)."""
    try:
        import velodyne_decoder  # noqa: F401
    except ImportError:
        print("velodyne: skipped (pip install 'deltaflow[velodyne]')")
        return None
    from deltaflow.data.velodyne import preprocess_velodyne, read_scans

    res = {}
    for folder, sensor in VELODYNE:
        (bag,) = [p for p in (SHARED / "data" / "real" / "velodyne_packets" / folder).iterdir() if p.is_dir()]
        path = out / "velodyne" / f"{folder}.h5"
        if not path.is_file():
            n = sum(1 for _ in read_scans(bag, sensor))
            poses = out / "velodyne" / f"{folder}_still.txt"
            poses.parent.mkdir(parents=True, exist_ok=True)
            np.savetxt(poses, np.tile(np.eye(4)[:3].ravel(), (n, 1)))      # the sensor stood still
            preprocess_velodyne(bag, path, model=sensor, poses_path=poses, progress=False)
        res[sensor] = static_epe(models, path)
    return res


def print_static(title: str, table: dict) -> None:
    print(f"\n{title}")
    print(f"  {'model':28s} {'mean':>7s} {'p90':>7s} {'>0.10 m':>8s} {'points':>8s}")
    for name, r in table.items():
        print(f"  {name:28s} {r['mean_epe']:7.4f} {r['p90']:7.4f} {100 * r['share_over_0.10']:7.1f}% {r['points']:8d}")


def main() -> int:
    import deltaflow

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", default=None,
                    help="a model to score (bundled name, weights file or checkpoint; repeatable; default deltaflow-sim)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = ap.parse_args()
    models = {"ego_motion": deltaflow.load("ego-motion", device="cpu")}
    for m in args.model or ["deltaflow-sim"]:
        models[Path(m).name if os.sep in m else m] = deltaflow.load(m, device="cpu")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
        print(f"load average {load}")
        av2 = av2_pair(models, out)
        print(f"\nreal AV2 pair ({AV2.name}), official metrics (targets: three-way ≤ 0.15 m, FS ≤ 0.05 m, "
              f"Mean Dynamic ≤ 0.5)")
        print(f"  {'model':28s} {'three-way':>9s} {'BS':>7s} {'FS':>7s} {'FD':>7s} {'Mean Dyn':>8s}")
        for name, r in av2.items():
            print(f"  {name:28s} {r['threeway']:9.4f} {r['BS']:7.4f} {r['FS']:7.4f} {r['FD']:7.4f} "
                  f"{r['dynamic_mean']:8.3f}")
        ouster = ouster_static(models, out)
        if ouster:
            print_static(f"real OS1-128 scans: EPE of non-ground points within {NEAR_M:g} m against ego flow "
                         f"(target: mean ≤ 0.05 m)", ouster)
        velodyne = velodyne_static(models, out)
        for sensor, table in (velodyne or {}).items():
            print_static(f"real {sensor} scans, sensor standing still: EPE of non-ground points within {NEAR_M:g} m "
                         f"against zero flow", table)
    print(json.dumps({"load": load, "av2_pair": av2, "ouster": ouster, "velodyne": velodyne}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
