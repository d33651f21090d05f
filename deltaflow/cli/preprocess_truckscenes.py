"""``deltaflow preprocess truckscenes DATAROOT OUT --version v1.0-mini|v1.0-trainval [--split train|val]``."""
from __future__ import annotations

import argparse

from deltaflow.cli.preprocess_scene_args import (add_dataroot_arguments, add_label_and_run_arguments,
                                              label_options, run_preprocess)

TRUCKSCENES_DESCRIPTION = """\
A MAN TruckScenes dataroot (JSON tables + LiDAR .pcd) -> OUT/<split>/<scene>.h5 per scene of the
official train/val split (truckscenes-devkit's lists), read without the devkit (docs/truckscenes.md).

frames: the first --lidars LiDAR's 10 Hz sweeps from the scene's first keyframe; each other LiDAR's
  closest sweep (<= 50 ms) merged in, all points in the ego frame (lidar_id = position in --lidars);
  the truck's own returns (|x| < 7 m, |y| < 2 m) dropped; group keys are timestamps in microseconds.
labels: keyframes only (2 Hz), for the pair keyframe -> next frame; the rest get the ego flow.
  --box-flow reference (default, the reference's): points in a box (length + |v| dt/2, height + 0.2 m,
  then x1.1) get the ego flow + the devkit's box velocity x dt, the larger where boxes overlap; boxes
  with <= 5 points of the merged cloud: not valid; the reference's class map.
  --box-flow next-box: points in a box (length and width x1.1) move with the screw motion to the
  instance's next annotation; a track's end or <= 5 lidar points: not valid; classes as in the docs.
  Ground: linefit, or z < 0.2 m in the ego frame.
errors: a missing table or field, a wrong --version, a missing .pcd or a non-finite point are one
  line naming the file, the record and the field.

example:
  deltaflow preprocess truckscenes /data/man-truckscenes out/ts --version v1.0-mini --workers 2"""


def register_truckscenes(sub) -> None:
    n = sub.add_parser("truckscenes", help="a MAN TruckScenes dataroot (v1.0-mini or v1.0-trainval, merged LiDARs)",
                       description=TRUCKSCENES_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataroot_arguments(n, version_required=False)
    n.add_argument("--lidars", default="LIDAR_LEFT,LIDAR_RIGHT",
                   help="comma-separated LiDARs to merge; the first gives the frame times (default: the "
                        "reference's LIDAR_LEFT,LIDAR_RIGHT)")
    n.add_argument("--box-flow", choices=["reference", "next-box"], default="reference",
                   help="keyframe box flow: the devkit's box velocity x dt, boxes grown as the reference's "
                        "(default), or the screw motion to the instance's next box (docs/truckscenes.md)")
    add_label_and_run_arguments(n, ego_returns_help="keep returns off the truck itself")
    n.set_defaults(func=_run_truckscenes)


def _run_truckscenes(args: argparse.Namespace) -> int:
    from deltaflow.data.truckscenes.convert import TruckScenesGTOptions
    from deltaflow.data.truckscenes.preprocess import preprocess_truckscenes
    from deltaflow.data.truckscenes.tables import LIDARS

    lidars = tuple(x.strip() for x in args.lidars.split(",") if x.strip())
    unknown = [x for x in lidars if x not in LIDARS]
    if not lidars or unknown or len(set(lidars)) != len(lidars):
        raise ValueError(f"--lidars {args.lidars}: give distinct names of {', '.join(LIDARS)}")
    return run_preprocess(preprocess_truckscenes, args, TruckScenesGTOptions(**label_options(args), lidars=lidars,
                                                                               box_flow=args.box_flow))
