"""A nuScenes dataroot → ``OUT/<split>/<scene>.h5`` per scene of the official splits, with index pickles.

The tables are read once here; each job of the one driver (:mod:`deltaflow.data.ingest.driver`) gets one
scene's plan (sweeps, poses, boxes) and writes its file atomically. Resumable: a finished file with the same schema, options and sweep count
is skipped. A bad scene (missing .pcd.bin, broken record…) is reported with its one-line error and
the other scenes go on; a missing table or a wrong version stops the run with one line.
"""
from __future__ import annotations

import time
from pathlib import Path

from deltaflow.data.h5io import is_current_output
from deltaflow.data.ingest.driver import LogJob, PreprocessSummary, check_shard, run_logs
from deltaflow.data.ingest.writer import LogResult
from deltaflow.data.nuscenes.convert import ScenePlan, convert_scene
from deltaflow.data.nuscenes.flow import NuScenesGTOptions
from deltaflow.data.nuscenes.splits import SPLITS, split_of
from deltaflow.data.nuscenes.tables import NuScenesTables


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


def _convert(spec: tuple, out_path: str, on_frame) -> LogResult:
    plan, options_json, trust_poses = spec
    return convert_scene(plan, out_path, NuScenesGTOptions.model_validate_json(options_json), on_frame=on_frame,
                         trust_poses=trust_poses)


def preprocess_nuscenes(dataroot: str | Path, out_dir: str | Path, version: str, split: str | None = None,
                        workers: int = 1, options: NuScenesGTOptions | None = None, overwrite: bool = False,
                        progress: bool = True, trust_poses: bool = False,
                        shard: tuple[int, int] = (0, 1)) -> PreprocessSummary:
    """Preprocess the scenes of ``split`` (default both) into ``out_dir/<split>/<scene>.h5``; a scene whose
    poses do not fit its sweeps fails (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``. The
    summary adds the per-worker rate and the scenes of no official split."""
    t_start = time.perf_counter()
    options = options or NuScenesGTOptions()
    check_shard(shard)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if split is not None and split not in SPLITS:
        raise ValueError(f"--split must be train or val, got {split!r}")
    splits = SPLITS if split is None else (split,)
    tables = NuScenesTables(dataroot, version)
    plans, unlisted = scene_plans(tables, splits)
    del tables
    out_dir = Path(out_dir)
    jobs = [LogJob(p.name, out_dir / p.split / f"{p.name}.h5", (p, options.model_dump_json(), trust_poses),
                   f"scene {p.name}", len(p.sweeps) // 2) for p in plans]
    return run_logs(_convert, jobs, workers=workers, shard=shard, overwrite=overwrite, progress=progress,
                    unit="scene", is_complete=lambda j: is_complete(j.out, j.spec[0], options),
                    index_dirs={f"{s} ": out_dir / s for s in splits}, t_start=t_start,
                    summary=PreprocessSummary(show_worker_rate=True, unlisted=unlisted))
