"""A TruckScenes dataroot → ``OUT/<split>/<scene>.h5`` per scene of the official splits, with index pickles.

The tables are read once here; each job of the one driver (:mod:`deltaflow.data.scene_preprocess`) gets one
scene's plan and writes its file atomically. Resumable (a finished file with the same options and
sweep count is skipped); a bad scene is one line and the others go on; a missing table or a wrong
version stops the run with one line.
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.data.ingest.driver import PreprocessSummary
from deltaflow.data.scene_preprocess import plan_scenes, preprocess_scenes
from deltaflow.data.truckscenes.convert import ScenePlan, TruckScenesGTOptions, convert_scene
from deltaflow.data.truckscenes.splits import split_of
from deltaflow.data.truckscenes.tables import TruckScenesTables


def scene_plans(tables: TruckScenesTables, splits: tuple[str, ...],
                lidars: tuple[str, ...]) -> tuple[list[ScenePlan], list[str]]:
    """Plans of the dataroot's scenes in ``splits`` (official lists), and the names of scenes in none;
    the keyframes (boxes) are those of the first LiDAR."""
    official = split_of(tables.version)
    sweeps_of = {name: tables.lidar_sweeps(name) for name in lidars}
    return plan_scenes(tables, official, splits, ScenePlan,
                       lambda scene: {lidar: sweeps_of[lidar].get(scene, []) for lidar in lidars},
                       keyframes_of=lambda sweeps: sweeps[lidars[0]])


def preprocess_truckscenes(dataroot: str | Path, out_dir: str | Path, version: str, split: str | None = None,
                           workers: int = 1, options: TruckScenesGTOptions | None = None, overwrite: bool = False,
                           progress: bool = True, trust_poses: bool = False,
                           shard: tuple[int, int] = (0, 1)) -> PreprocessSummary:
    """Preprocess the scenes of ``split`` (default both) into ``out_dir/<split>/<scene>.h5``."""
    options = options or TruckScenesGTOptions()
    return preprocess_scenes(lambda splits: scene_plans(TruckScenesTables(dataroot, version), splits, options.lidars),
                             convert_scene, options, out_dir, split,
                             frames_of=lambda p: len(p.sweeps[options.lidars[0]]),
                             sweeps_of=lambda p: p.num_sweeps, workers=workers, overwrite=overwrite,
                             progress=progress, trust_poses=trust_poses, shard=shard)
