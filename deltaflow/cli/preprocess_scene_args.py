"""The arguments and the run that ``deltaflow preprocess nuscenes`` and ``preprocess truckscenes`` share
(both datasets have nuScenes' schema, official splits and box labels)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

from deltaflow.cli.preprocess import SHARD_HELP, TRUST_POSES_HELP


def add_dataroot_arguments(n: argparse.ArgumentParser, version_required: bool) -> None:
    """DATAROOT, OUT, --version (required, or v1.0-mini by default) and --split."""
    n.add_argument("dataroot", type=Path, help="the folder holding samples/, sweeps/ and v1.0-*/")
    n.add_argument("out_dir", type=Path, help="output folder: <split>/<scene>.h5 and each split's index pickles")
    if version_required:
        n.add_argument("--version", required=True, choices=["v1.0-mini", "v1.0-trainval"], help="the table version")
    else:
        n.add_argument("--version", default="v1.0-mini", choices=["v1.0-mini", "v1.0-trainval"],
                       help="the table version (default v1.0-mini)")
    n.add_argument("--split", choices=["train", "val"], default=None, help="one official split (default both)")


def add_label_and_run_arguments(n: argparse.ArgumentParser, ego_returns_help: str) -> None:
    """--workers, the label and ground options, resume, sharding and progress."""
    from deltaflow.data.ground import GROUND_METHODS

    n.add_argument("--workers", type=int, default=1, help="processes (one scene each)")
    n.add_argument("--ground", choices=[g for g in GROUND_METHODS if g != "auto"], default="linefit",
                   help="ground points: linefit (default, the reference's), a RANSAC plane per frame, or none")
    n.add_argument("--ground-threshold", type=float, default=0.3, help="metres (default 0.3)")
    n.add_argument("--ground-rule", choices=["reference", "deltaflow"], default="reference",
                   help="reference (default): linefit as the reference's extractor runs it for this dataset (its "
                        "parameters, its frame, its low-point rule); deltaflow: linefit's default parameters on each "
                        "frame moved to its RANSAC plane, the plane where linefit fails (the other sources' rule)")
    n.add_argument("--box-scale", type=float, default=1.1,
                   help="factor on box length and width for the point-in-box test (default 1.1, the reference's)")
    n.add_argument("--min-box-points", type=int, default=5,
                   help="points in boxes with at most this many lidar points are not valid (default 5)")
    n.add_argument("--keep-ego-returns", action="store_true", help=ego_returns_help)
    n.add_argument("--overwrite", action="store_true", help="rewrite scenes that are already complete")
    n.add_argument("--trust-poses", action="store_true", help=TRUST_POSES_HELP)
    n.add_argument("--shard", default="0/1", metavar="I/N", help=SHARD_HELP)
    n.add_argument("--no-progress", action="store_true", help="no progress bars")


def label_options(args: argparse.Namespace) -> dict:
    """The label options' fields that the shared arguments set."""
    return dict(ground=args.ground, ground_threshold_m=args.ground_threshold, ground_rule=args.ground_rule,
                box_scale_lw=args.box_scale,
                min_box_points=args.min_box_points, remove_ego_returns=not args.keep_ego_returns)


def run_preprocess(preprocess: Callable, args: argparse.Namespace, options) -> int:
    """``preprocess`` (``preprocess_nuscenes`` or ``preprocess_truckscenes``) with the shared arguments;
    prints the summary; exit status 1 if a scene failed."""
    from deltaflow.data.ingest.driver import parse_shard

    summary = preprocess(args.dataroot, args.out_dir, args.version, split=args.split, workers=args.workers,
                         trust_poses=args.trust_poses, shard=parse_shard(args.shard), options=options,
                         overwrite=args.overwrite, progress=not args.no_progress)
    print(summary)
    return 0 if summary.ok else 1
