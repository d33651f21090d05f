"""The official nuScenes scene splits (``nuscenes.utils.splits`` of nuscenes-devkit 1.2.0).

The devkit pins numpy < 2, so its lists are stored here as data (``splits.json``, written from the
devkit; tests/data/nuscenes compares them with it whenever ``.venv-nuscenes`` exists). Only the
official lists are used: no scene is in both splits (the reference processed v1.0-mini by scene
*position*, not name, which put val scenes into train).
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

VERSIONS = ("v1.0-mini", "v1.0-trainval")
SPLITS = ("train", "val")


@lru_cache(maxsize=None)
def _table() -> dict:
    data = json.loads((Path(__file__).with_name("splits.json")).read_text())
    for version in VERSIONS:
        both = set(data[version]["train"]) & set(data[version]["val"])
        assert not both, f"official {version} splits overlap: {sorted(both)[:3]}"
    return data


def check_version(version: str) -> str:
    if version not in VERSIONS:
        raise ValueError(f"nuScenes version {version!r} is not supported: use one of {', '.join(VERSIONS)} "
                         f"(v1.0-test has no annotations, so no flow labels)")
    return version


def scene_names(version: str, split: str) -> list[str]:
    """Official scene names of ``split`` (train or val) of ``version``."""
    check_version(version)
    if split not in SPLITS:
        raise ValueError(f"nuScenes split {split!r}: use train or val")
    return list(_table()[version][split])


def split_of(version: str) -> dict[str, str]:
    """scene name → its official split."""
    return {name: split for split in SPLITS for name in scene_names(version, split)}
