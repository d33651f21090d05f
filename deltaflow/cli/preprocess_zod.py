"""``deltaflow preprocess zod DATAROOT OUT [--version mini|full] [--split train|val]``."""
from __future__ import annotations

import argparse
from pathlib import Path

from deltaflow.cli.preprocess_scene_args import add_label_and_run_arguments, label_options, run_preprocess

ZOD_DESCRIPTION = """\
A Zenseact Open Dataset root (ZOD Sequences, or --subset drives) -> OUT/<split>/<id>.h5 per sequence of
the official train/val split (the root's trainval-<subset>-<version>.json), read without the devkit
(docs/zod.md).

frames: every --camera-stride-th front-camera frame (the reference's 4), counted from the keyframe's;
  each takes the closest VLS-128 scan moved by the ego motion to the camera time, in the LiDAR frame,
  pose world_SE3_lidar from ego_motion.json; the car's own returns dropped; group keys are microseconds.
labels: none by default (the reference writes none: ZOD has no motion labels). --labels keyframe: the
  keyframe's pair gets the ego flow, points in boxes of movable classes (or with <= 5 points) not valid,
  the boxes' AV2 classes and instances. Ground: linefit with the reference's ZOD parameters.
errors: a missing file or sequence, a NaN point, an unknown field, a wrong dtype or a truncated file are
  one line naming the file, the frame and the field.

example:
  deltaflow preprocess zod /data/zod out/zod --version mini --workers 2"""


def register_zod(sub) -> None:
    n = sub.add_parser("zod", help="a Zenseact Open Dataset root (ZOD Sequences or Drives, mini or full)",
                       description=ZOD_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    n.add_argument("dataroot", type=Path, help="the folder holding trainval-<subset>-<version>.json and <subset>/")
    n.add_argument("out_dir", type=Path, help="output folder: <split>/<id>.h5 and each split's index pickles")
    n.add_argument("--version", default="mini", choices=["mini", "full"], help="the devkit's version (default mini)")
    n.add_argument("--split", choices=["train", "val"], default=None, help="one official split (default both)")
    n.add_argument("--subset", default="sequences", choices=["sequences", "drives"],
                   help="ZOD Sequences (default) or ZOD Drives (the reference's)")
    n.add_argument("--camera-stride", type=int, default=4,
                   help="every n-th front-camera frame is a frame (default 4, the reference's)")
    n.add_argument("--short-range-lidars", action="store_true",
                   help="keep the two 16-beam short-range LiDARs too (lidar_id 1, 2; the reference keeps the VLS-128 only)")
    n.add_argument("--labels", choices=["none", "keyframe"], default="none",
                   help="none (default, the reference's) or the annotated keyframe's pair (docs/zod.md)")
    add_label_and_run_arguments(n, ego_returns_help="keep returns off the car itself (the devkit drops them)")
    n.set_defaults(func=_run_zod)


def _run_zod(args: argparse.Namespace) -> int:
    from deltaflow.data.zod.convert import ZodOptions
    from deltaflow.data.zod.preprocess import preprocess_zod

    return run_preprocess(preprocess_zod, args, ZodOptions(**label_options(args), subset=args.subset,
                                                           camera_stride=args.camera_stride,
                                                           short_range_lidars=args.short_range_lidars,
                                                           labels=args.labels))
