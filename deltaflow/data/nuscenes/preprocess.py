"""A nuScenes dataroot → ``OUT/<split>/<scene>.h5`` per scene of the official splits, with index pickles.

The tables are read once here; each job of the one driver (:mod:`deltaflow.data.scene_preprocess`) gets one
scene's plan (sweeps, poses, boxes) and writes its file atomically. Resumable: a finished file with the same schema, options and sweep count
is skipped. A bad scene (missing .pcd.bin, broken record…) is reported with its one-line error and
the other scenes go on; a missing table or a wrong version stops the run with one line.
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.data.ingest.driver import PreprocessSummary
from deltaflow.data.nuscenes.convert import ScenePlan, convert_scene
from deltaflow.data.nuscenes.flow import NuScenesGTOptions
from deltaflow.data.nuscenes.splits import split_of
from deltaflow.data.nuscenes.tables import NuScenesTables
from deltaflow.data.scene_preprocess import plan_scenes, preprocess_scenes


def scene_plans(tables: NuScenesTables, splits: tuple[str, ...]) -> tuple[list[ScenePlan], list[str]]:
    """Plans of the dataroot's scenes in ``splits`` (official lists), and the names of scenes in none."""
    official = split_of(tables.version)
    sweeps_of = tables.lidar_sweeps()
    return plan_scenes(tables, official, splits, ScenePlan, lambda scene: sweeps_of.get(scene, []))


def preprocess_nuscenes(dataroot: str | Path, out_dir: str | Path, version: str, split: str | None = None,
                        workers: int = 1, options: NuScenesGTOptions | None = None, overwrite: bool = False,
                        progress: bool = True, trust_poses: bool = False,
                        shard: tuple[int, int] = (0, 1)) -> PreprocessSummary:
    """Preprocess the scenes of ``split`` (default both) into ``out_dir/<split>/<scene>.h5``; a scene whose
    poses do not fit its sweeps fails (:mod:`deltaflow.data.pose_check`) unless ``trust_poses``. The
    summary adds the per-worker rate and the scenes of no official split."""
    return preprocess_scenes(lambda splits: scene_plans(NuScenesTables(dataroot, version), splits), convert_scene,
                             options or NuScenesGTOptions(), out_dir, split,
                             frames_of=lambda p: len(p.sweeps) // 2,     # 20 Hz sweeps → 10 Hz frames
                             sweeps_of=lambda p: len(p.sweeps), workers=workers, overwrite=overwrite,
                             progress=progress, trust_poses=trust_poses, shard=shard)
