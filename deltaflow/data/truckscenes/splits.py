"""The official TruckScenes scene splits (``truckscenes.utils.splits`` of truckscenes-devkit 1.2.0),
stored as data (``splits.json``; tests/data/truckscenes compares it with the devkit). Scenes are
matched by name: no scene is in both splits."""
from __future__ import annotations

from pathlib import Path

from deltaflow.data.official_splits import SPLITS, VERSIONS, OfficialSplits

__all__ = ["SPLITS", "VERSIONS", "check_version", "scene_names", "split_of"]

_OFFICIAL = OfficialSplits("TruckScenes", Path(__file__).with_name("splits.json"))
check_version = _OFFICIAL.check_version
scene_names = _OFFICIAL.scene_names
split_of = _OFFICIAL.split_of
