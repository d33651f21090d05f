"""A nuScenes dataroot → ``OUT/<split>/<scene>.h5`` per scene of the official splits, with index pickles.

The tables are read once here; each worker process gets one scene's plan (sweeps, poses, boxes) and
writes its file atomically. Resumable: a finished file with the same schema, options and sweep count
is skipped. A bad scene (missing .pcd.bin, broken record…) is reported with its one-line error and
the other scenes go on; a missing table or a wrong version stops the run with one line.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from deltaflow.atomic_write import stale_temporaries
from deltaflow.data.h5io import is_current_output
from deltaflow.data.index import write_index_files
from deltaflow.data.nuscenes.convert import ScenePlan, convert_scene
from deltaflow.data.nuscenes.flow import NuScenesGTOptions
from deltaflow.data.nuscenes.splits import SPLITS, split_of
from deltaflow.data.nuscenes.tables import NuScenesTables
from deltaflow.data.preprocess import PreprocessSummary
from deltaflow.data.worker_pool import failure_message, frame_callback, run_jobs


def scene_plans(tables: NuScenesTables, splits: tuple[str, ...]) -> tuple[list[ScenePlan], list[str]]:
    """Plans of the dataroot's scenes in ``splits`` (official lists), and the names of scenes in none."""
    official = split_of(tables.version)
    sweeps_of = tables.lidar_sweeps()
    plans, unlisted = [], []
    for scene in tables.rows["scene"]:
        name = scene["name"]
        if name not in official:
            unlisted.append(name)
            continue
        if official[name] not in splits:
            continue
        sweeps = sweeps_of.get(scene["token"], [])
        boxes = {s.sample_token: tables.boxes(s.sample_token) for s in sweeps if s.is_key_frame}
        tokens = sorted({b.instance_token for bs in boxes.values() for b in bs})
        plans.append(ScenePlan(name=name, split=official[name], version=tables.version, sweeps=sweeps,
                               boxes=boxes, instance_ids={t: i + 1 for i, t in enumerate(tokens)}))
    return plans, unlisted


def is_complete(out_path: Path, plan: ScenePlan, options: NuScenesGTOptions) -> bool:
    return is_current_output(out_path, options, len(plan.sweeps))


def _run_scene(plan: ScenePlan, out_path: str, options_json: str, trust_poses: bool = False):
    """(scene, frames, points, segments, seconds, error or None); never raises for a bad scene."""
    t0 = time.perf_counter()
    for stale in stale_temporaries(Path(out_path)):
        stale.unlink(missing_ok=True)
    try:
        r = convert_scene(plan, out_path, NuScenesGTOptions.model_validate_json(options_json), on_frame=frame_callback(),
                          trust_poses=trust_poses)
        return plan.name, r.frames, r.points, r.segments, time.perf_counter() - t0, None
    except Exception as err:  # reported per scene; the run goes on
        return plan.name, 0, 0, 0, time.perf_counter() - t0, failure_message(err, plan.name, f"scene {plan.name}", out_path)


@dataclass
class NuScenesSummary(PreprocessSummary):
    """The AV2 summary plus the per-worker rate and the scenes of no official split."""

    worker_seconds: float = 0.0      # summed over scenes: conversion time of one worker
    unlisted: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        lines = [super().__str__()]
        if self.worker_seconds > 0:
            lines.append(f"per worker: {self.frames / self.worker_seconds:.2f} frames/s "
                         f"({self.frames} frames in {self.worker_seconds:.1f} s of conversion)")
        if self.unlisted:
            lines.append(f"skipped {len(self.unlisted)} scene(s) in no official split: {', '.join(self.unlisted[:5])}")
        return "\n".join(lines)


def preprocess_nuscenes(dataroot: str | Path, out_dir: str | Path, version: str, split: str | None = None,
                        workers: int = 1, options: NuScenesGTOptions | None = None, overwrite: bool = False,
                        progress: bool = True, trust_poses: bool = False) -> NuScenesSummary:
    """Preprocess the scenes of ``split`` (default both) into ``out_dir/<split>/<scene>.h5``; a scene whose
    poses do not fit its sweeps fails (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``."""
    t_start = time.perf_counter()
    options = options or NuScenesGTOptions()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if split is not None and split not in SPLITS:
        raise ValueError(f"--split must be train or val, got {split!r}")
    splits = SPLITS if split is None else (split,)
    tables = NuScenesTables(dataroot, version)
    plans, unlisted = scene_plans(tables, splits)
    del tables
    out_dir = Path(out_dir)
    summary = NuScenesSummary(logs_total=len(plans))
    summary.unlisted = unlisted
    todo = []
    for plan in plans:
        out_path = out_dir / plan.split / f"{plan.name}.h5"
        if not overwrite and is_complete(out_path, plan, options):
            summary.logs_skipped.append(plan.name)
        else:
            todo.append((plan, str(out_path)))
    log_bar = tqdm(total=len(todo), desc="scenes", unit="scene", disable=not progress, position=0)
    frame_bar = tqdm(total=sum(len(p.sweeps) // 2 for p, _ in todo), desc="frames", unit="frame",
                     disable=not progress, position=1)

    def record(result) -> None:
        name, frames, points, segments, seconds, err = result
        summary.worker_seconds += seconds
        summary.add_result(name, frames, points, segments, err)
        log_bar.update(1)

    try:
        run_jobs(_run_scene, [(plan, o, options.model_dump_json(), trust_poses) for plan, o in todo], workers, frame_bar, record)
    finally:
        log_bar.close()
        frame_bar.close()
    for s in splits:
        if (out_dir / s).is_dir():
            counts = write_index_files(out_dir / s)
            summary.index_counts.update({f"{s} {k}": v for k, v in counts.items()})
    summary.seconds = time.perf_counter() - t_start
    return summary
