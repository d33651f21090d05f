"""A ZOD dataroot → ``OUT/<split>/<sequence>.h5`` per sequence of the official train/val split (the
dataroot's ``trainval-<subset>-<version>.json``), with index pickles.

The sequence list is read once here; each job of the one driver (:mod:`deltaflow.data.scene_preprocess`)
gets one sequence's info and writes its file atomically. Resumable (a finished file with the same options
and scan count is skipped); a bad sequence is one line and the others go on; a missing or broken
sequence list stops the run with one line.
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.data.ingest.driver import PreprocessSummary
from deltaflow.data.scene_preprocess import preprocess_scenes
from deltaflow.data.zod.convert import ZodOptions, convert_sequence
from deltaflow.data.zod.records import SequenceInfo, read_trainval


def sequence_plans(root: str | Path, subset: str, version: str,
                   splits: tuple[str, ...]) -> tuple[list[SequenceInfo], list[str]]:
    by_split, unlisted = read_trainval(root, subset, version)
    return [info for s in splits for info in by_split[s]], unlisted


def preprocess_zod(dataroot: str | Path, out_dir: str | Path, version: str = "mini", split: str | None = None,
                   workers: int = 1, options: ZodOptions | None = None, overwrite: bool = False,
                   progress: bool = True, trust_poses: bool = False,
                   shard: tuple[int, int] = (0, 1)) -> PreprocessSummary:
    """Preprocess the sequences of ``split`` (default both) into ``out_dir/<split>/<id>.h5``."""
    options = options or ZodOptions()
    return preprocess_scenes(lambda splits: sequence_plans(dataroot, options.subset, version, splits),
                             convert_sequence, options, out_dir, split,
                             frames_of=lambda p: -(-len(p.camera_us) // options.camera_stride),
                             sweeps_of=lambda p: len(p.lidar), workers=workers, overwrite=overwrite,
                             progress=progress, trust_poses=trust_poses, shard=shard)
