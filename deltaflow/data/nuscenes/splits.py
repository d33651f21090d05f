"""The official nuScenes scene splits (``nuscenes.utils.splits`` of nuscenes-devkit 1.2.0).

The devkit pins numpy < 2, so its lists are stored here as data (``splits.json``, written from the
devkit; tests/data/nuscenes compares them with it whenever ``.venv-nuscenes`` exists). Only the
official lists are used: no scene is in both splits (the reference processed v1.0-mini by scene
*position*, not name, which put val scenes into train).
"""
from __future__ import annotations

from pathlib import Path

from deltaflow.data.official_splits import SPLITS, VERSIONS, OfficialSplits

__all__ = ["SPLITS", "VERSIONS", "check_version", "scene_names", "split_of"]

_OFFICIAL = OfficialSplits("nuScenes", Path(__file__).with_name("splits.json"))
check_version = _OFFICIAL.check_version
scene_names = _OFFICIAL.scene_names
split_of = _OFFICIAL.split_of
