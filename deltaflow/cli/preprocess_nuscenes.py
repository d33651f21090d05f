"""``deltaflow preprocess nuscenes DATAROOT OUT --version v1.0-mini|v1.0-trainval [--split train|val]``."""
from __future__ import annotations

import argparse

from deltaflow.cli.preprocess_scene_args import (add_dataroot_arguments, add_label_and_run_arguments,
                                              label_options, run_preprocess)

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
    n = sub.add_parser("nuscenes", help="a nuScenes dataroot (v1.0-mini or v1.0-trainval tables, LIDAR_TOP sweeps)",
                       description=NUSCENES_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataroot_arguments(n, version_required=True)
    add_label_and_run_arguments(n, ego_returns_help="keep returns off the ego's own roof")
    n.set_defaults(func=_run_nuscenes)


def _run_nuscenes(args: argparse.Namespace) -> int:
    from deltaflow.data.nuscenes.flow import NuScenesGTOptions
    from deltaflow.data.nuscenes.preprocess import preprocess_nuscenes

    return run_preprocess(preprocess_nuscenes, args, NuScenesGTOptions(**label_options(args)))
