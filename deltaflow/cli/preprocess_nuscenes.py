"""``deltaflow preprocess nuscenes DATAROOT OUT --version v1.0-mini|v1.0-trainval [--split train|val]``."""
from __future__ import annotations

import argparse
from pathlib import Path

from deltaflow.cli.preprocess import SHARD_HELP, TRUST_POSES_HELP

NUSCENES_DESCRIPTION = """\
A nuScenes dataroot (JSON tables + LIDAR_TOP .pcd.bin) -> OUT/<split>/<scene>.h5 per scene of the
official train/val split (nuscenes-devkit's lists; no scene in both), read without the devkit
(docs/nuscenes.md).

frames: LIDAR_TOP 20 Hz -> 10 Hz from the first keyframe: every keyframe, and between keyframes the
  sweeps >= 75 ms after the last kept one and >= 75 ms before the next keyframe (every second sweep);
  points in the ego frame, the ego's roof returns dropped; group keys are timestamps in microseconds.
labels: only keyframes carry them (nuScenes annotates 2 Hz), for the pair keyframe -> next 10 Hz
  frame: points in a box (length and width x1.1) move with the box's rigid motion to that time (the
  screw motion to the instance's next annotation), the rest get the ego flow; points in a box whose
  track ends there or with <= 5 lidar points are not valid. Classes -> AV2 categories (table in the
  docs). Ground by linefit. eval_mask (not ground) on every labelled keyframe.
errors: a missing table or field, a wrong --version, a missing or truncated .pcd.bin are one line
  naming the file, the record and the field.

example:
  deltaflow preprocess nuscenes /data/nuscenes out/nus --version v1.0-trainval --split val --workers 4"""


def register_nuscenes(sub) -> None:
    from deltaflow.data.ground import GROUND_METHODS

    n = sub.add_parser("nuscenes", help="a nuScenes dataroot (v1.0-mini or v1.0-trainval tables, LIDAR_TOP sweeps)",
                       description=NUSCENES_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    n.add_argument("dataroot", type=Path, help="the folder holding samples/, sweeps/ and v1.0-*/")
    n.add_argument("out_dir", type=Path, help="output folder: <split>/<scene>.h5 and each split's index pickles")
    n.add_argument("--version", required=True, choices=["v1.0-mini", "v1.0-trainval"], help="the table version")
    n.add_argument("--split", choices=["train", "val"], default=None, help="one official split (default both)")
    n.add_argument("--workers", type=int, default=1, help="processes (one scene each)")
    n.add_argument("--ground", choices=[g for g in GROUND_METHODS if g != "auto"], default="linefit",
                   help="ground points: linefit (default, the reference's), a RANSAC plane per frame, or none")
    n.add_argument("--ground-threshold", type=float, default=0.3, help="metres (default 0.3)")
    n.add_argument("--box-scale", type=float, default=1.1,
                   help="factor on box length and width for the point-in-box test (default 1.1, the reference's)")
    n.add_argument("--min-box-points", type=int, default=5,
                   help="points in boxes with at most this many lidar points are not valid (default 5)")
    n.add_argument("--keep-ego-returns", action="store_true", help="keep returns off the ego's own roof")
    n.add_argument("--overwrite", action="store_true", help="rewrite scenes that are already complete")
    n.add_argument("--trust-poses", action="store_true", help=TRUST_POSES_HELP)
    n.add_argument("--shard", default="0/1", metavar="I/N", help=SHARD_HELP)
    n.add_argument("--no-progress", action="store_true", help="no progress bars")
    n.set_defaults(func=_run_nuscenes)


def _run_nuscenes(args: argparse.Namespace) -> int:
    from deltaflow.data.nuscenes.flow import NuScenesGTOptions
    from deltaflow.data.ingest.driver import parse_shard
    from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes

    options = NuScenesGTOptions(ground=args.ground, ground_threshold_m=args.ground_threshold,
                                box_scale_lw=args.box_scale, min_box_points=args.min_box_points,
                                remove_ego_returns=not args.keep_ego_returns)
    summary = preprocess_nuscenes(args.dataroot, args.out_dir, args.version, split=args.split, workers=args.workers, trust_poses=args.trust_poses,
                                  shard=parse_shard(args.shard),
                                  options=options, overwrite=args.overwrite, progress=not args.no_progress)
    print(summary)
    return 0 if summary.ok else 1
