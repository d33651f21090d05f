"""The preprocessing driver of the datasets with official train/val splits of scenes (nuScenes, MAN
TruckScenes, ZOD): a dataroot's scenes of the official splits → ``OUT/<split>/<scene>.h5``, one job of
:mod:`deltaflow.data.ingest.driver` per scene. Each dataset gives its scene plans and its ``convert_scene``
(``plan_scenes`` makes the plans of the nuScenes-schema tables)."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

from deltaflow.data.h5io import is_current_output
from deltaflow.data.ingest.driver import LogJob, PreprocessSummary, check_shard, run_logs
from deltaflow.data.ingest.writer import LogResult
from deltaflow.data.official_splits import SPLITS
from deltaflow.data.nuscenes.tables import NuScenesTables


def plan_scenes(tables: NuScenesTables, split_of: dict[str, str], splits: tuple[str, ...], plan_type: type,
                sweeps_of: Callable[[str], Any], keyframes_of: Callable[[Any], list] = lambda sweeps: sweeps,
                ) -> tuple[list, list[str]]:
    """Plans (``plan_type``) of the dataroot's scenes in ``splits`` (``split_of``: the official lists),
    and the names of the scenes in none. ``sweeps_of(scene token)`` gives a scene's sweeps, and
    ``keyframes_of(those sweeps)`` the sweeps whose keyframes give the boxes."""
    plans, unlisted = [], []
    for scene in tables.rows["scene"]:
        name = scene["name"]
        if name not in split_of:
            unlisted.append(name)
            continue
        if split_of[name] not in splits:
            continue
        sweeps = sweeps_of(scene["token"])
        boxes = {s.sample_token: tables.boxes(s.sample_token) for s in keyframes_of(sweeps) if s.is_key_frame}
        tokens = sorted({b.instance_token for bs in boxes.values() for b in bs})
        plans.append(plan_type(name=name, split=split_of[name], version=tables.version, sweeps=sweeps,
                               boxes=boxes, instance_ids={t: i + 1 for i, t in enumerate(tokens)}))
    return plans, unlisted


def convert_job(spec: tuple, out_path: str, on_frame) -> LogResult:
    """One scene's job: the options travel as JSON (a worker rebuilds them with their class)."""
    convert_scene, options_type, plan, options_json, trust_poses = spec
    return convert_scene(plan, out_path, options_type.model_validate_json(options_json), on_frame=on_frame,
                         trust_poses=trust_poses)


def preprocess_scenes(plans_of: Callable[[tuple[str, ...]], tuple[list, list[str]]], convert_scene: Callable,
                      options: Any, out_dir: str | Path, split: str | None, *, frames_of: Callable[[Any], int],
                      sweeps_of: Callable[[Any], int], workers: int, overwrite: bool, progress: bool,
                      trust_poses: bool, shard: tuple[int, int]) -> PreprocessSummary:
    """Preprocess the scenes that ``plans_of(splits)`` plans (it reads the tables: they are freed before
    the workers start) for ``split`` (default both). ``frames_of(plan)`` sizes the frame bar;
    ``sweeps_of(plan)`` is the source sweep count a finished file must record to be skipped."""
    t_start = time.perf_counter()
    check_shard(shard)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if split is not None and split not in SPLITS:
        raise ValueError(f"--split must be train or val, got {split!r}")
    splits = SPLITS if split is None else (split,)
    plans, unlisted = plans_of(splits)
    out_dir = Path(out_dir)
    jobs = [LogJob(p.name, out_dir / p.split / f"{p.name}.h5",
                   (convert_scene, type(options), p, options.model_dump_json(), trust_poses),
                   f"scene {p.name}", frames_of(p)) for p in plans]
    return run_logs(convert_job, jobs, workers=workers, shard=shard, overwrite=overwrite, progress=progress,
                    unit="scene", is_complete=lambda j: is_current_output(j.out, options, sweeps_of(j.spec[2])),
                    index_dirs={f"{s} ": out_dir / s for s in splits}, t_start=t_start,
                    summary=PreprocessSummary(show_worker_rate=True, unlisted=unlisted))
