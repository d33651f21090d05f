"""Real-sensor readers: frames/s per worker, the poses check on good and bad poses, and real-scan scores.

    python benchmarks/real_sensors.py [--model CKPT] [--sequences 2] [--frames 30] [--seed 5] [--out DIR]

1. KITTI: simulated SemanticKITTI sequences in KITTI's own conventions (``deltaflow simulate --format
   kitti``: cam0 poses.txt, calib.txt Tr, moving classes 252–259) → ``preprocess kitti``; the poses check
   of the right (Velodyne) poses and of the cam0 poses given to ``preprocess folder`` as they are; static
   EPE and moving-object IoU (``deltaflow eval``) of ego-motion flow and, with ``--model``, of a model.
2. Ouster (../shared/data/real/ouster_os1_128, needs ouster-sdk): the pcap with its published poses, with
   KISS-ICP, and with the poses turned into camera-frame poses.
3. Velodyne (../shared/data/real/velodyne_packets/vlp16, needs velodyne-decoder): a bag of raw packets of a
   standing sensor with standing poses, and with poses that drive 1 m per scan.
Prints one line per case and, last, one JSON line. The load average is printed beside the rates.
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
REAL = Path(os.environ.get("DELTAFLOW_SHARED", REPO.parent / "shared")) / "data" / "real"


def _check_line(fn) -> str:
    try:
        return fn()["pose_check"]
    except ValueError as err:        # a refused log: its one-line message
        return str(err)


def kitti(out: Path, sequences: int, frames: int, seed: int, model: str | None) -> dict:
    from deltaflow.data.folder import preprocess_folder
    from deltaflow.data.kitti import preprocess_kitti
    from deltaflow.metrics.evaluate import evaluate_logs
    from deltaflow.models import ModelSpec
    from deltaflow.sim.kitti_writer import simulate_kitti

    seqs = simulate_kitti(out / "sequences", sequences, frames, seed=seed, progress=False)
    results = preprocess_kitti(out / "sequences", out / "h5", progress=False, overwrite=True)
    rate = sum(r["frames"] for r in results) / sum(r["seconds"] for r in results)
    print(f"kitti: {sum(r['frames'] for r in results)} scans at {rate:.2f} scans/s per worker "
          f"(load {os.getloadavg()[0]:.2f})")
    print(f"  right poses (cam0 → Velodyne with Tr): {results[0]['pose_check']}")
    bad = _check_line(lambda: preprocess_folder(seqs[0] / "velodyne", out / "folder.h5", seqs[0] / "poses.txt",
                                                progress=False))
    print(f"  cam0 poses through preprocess folder: {bad}")
    scores = {}
    for name, source in (("ego-motion", "ego-motion"), *((("model", model),) if model else ())):
        res = evaluate_logs(out / "h5", model=ModelSpec(source), index="flow")
        m = res["moving"]
        scores[name] = {k: m[k] for k in ("IoU", "precision", "recall", "static_EPE", "moving_points", "static_points")}
        scores[name]["threeway_BS"] = res["threeway"]["BS"]
        print(f"  {name}: moving IoU {m['IoU']:.4f} (precision {m['precision']:.4f}, recall {m['recall']:.4f}), "
              f"static EPE {m['static_EPE']:.4f} m over {m['static_points']:,} static and {m['moving_points']:,} "
              f"moving points, {res['num_frames']} frames")
    return {"scans_per_s": rate, "right": results[0]["pose_check"], "cam0": bad, "scores": scores}


def ouster(out: Path) -> dict | None:
    try:
        import ouster.sdk  # noqa: F401
    except ImportError:
        print("ouster: skipped (pip install 'deltaflow[ouster]')")
        return None
    from deltaflow.data.ouster import preprocess_ouster
    from deltaflow.geometry import inverse_se3
    from deltaflow.sim.kitti_writer import KITTI_00_TR

    d = REAL / "ouster_os1_128"
    pcap, poses = d / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap", d / "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"
    good = preprocess_ouster(pcap, out / "os.h5", poses_path=poses, progress=False)
    print(f"ouster: {good['scans']} scans at {good['frames_per_s']:.2f} scans/s per worker (load "
          f"{os.getloadavg()[0]:.2f}), deskew took out up to {good['max_skew_m']:.3f} m")
    print(f"  published poses: {good['pose_check']}")
    kiss = _check_line(lambda: preprocess_ouster(pcap, out / "os_kiss.h5", odometry="kiss-icp", progress=False))
    print(f"  kiss-icp: {kiss}")
    P = np.tile(np.eye(4), (3, 1, 1))
    P[:, :3] = np.loadtxt(poses).reshape(-1, 3, 4)
    cam = KITTI_00_TR @ P @ inverse_se3(KITTI_00_TR)
    np.savetxt(out / "cam.txt", cam[:, :3].reshape(3, 12))
    bad = _check_line(lambda: preprocess_ouster(pcap, out / "os_cam.h5", poses_path=out / "cam.txt", progress=False))
    print(f"  camera-frame poses: {bad}")
    return {"scans_per_s": good["frames_per_s"], "right": good["pose_check"], "kiss": kiss, "cam0": bad}


def velodyne(out: Path) -> dict | None:
    try:
        import velodyne_decoder  # noqa: F401
    except ImportError:
        print("velodyne: skipped (pip install 'deltaflow[velodyne]')")
        return None
    from deltaflow.data.velodyne import preprocess_velodyne

    bag = REAL / "velodyne_packets" / "vlp16" / "1673400471837873222"
    still = np.tile(np.eye(4)[:3].ravel(), (4, 1))
    np.savetxt(out / "still.txt", still)
    drive = still.copy()
    drive[:, 3] = np.arange(4.0)                    # 1 m forward per scan: not what the scans show
    np.savetxt(out / "drive.txt", drive)
    good = preprocess_velodyne(bag, out / "v.h5", "VLP-16", poses_path=out / "still.txt", progress=False)
    print(f"velodyne: {good['scans']} scans at {good['frames_per_s']:.2f} scans/s per worker (load "
          f"{os.getloadavg()[0]:.2f})")
    print(f"  standing poses: {good['pose_check']}")
    bad = _check_line(lambda: preprocess_velodyne(bag, out / "v_bad.h5", "VLP-16", poses_path=out / "drive.txt",
                                                  progress=False))
    print(f"  driving poses: {bad}")
    return {"scans_per_s": good["frames_per_s"], "right": good["pose_check"], "wrong": bad}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None, help="a checkpoint to score on the SemanticKITTI-style logs")
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        print(f"load average {os.getloadavg()[0]:.2f}")
        res = {"kitti": kitti(out / "kitti", args.sequences, args.frames, args.seed, args.model),
               "ouster": ouster(out), "velodyne": velodyne(out), "load_average": os.getloadavg()[0]}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
