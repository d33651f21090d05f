"""The official train/val scene lists of a nuScenes-schema dataset (nuScenes, MAN TruckScenes), stored
as data (the devkits' ``utils.splits``, written to a ``splits.json``). Scenes are matched by name, and
no scene may be in both splits."""
from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

VERSIONS = ("v1.0-mini", "v1.0-trainval")
SPLITS = ("train", "val")


class OfficialSplits:
    """The lists of ``path`` for ``dataset`` (its name in messages); read once, on first use."""

    def __init__(self, dataset: str, path: Path):
        self.dataset, self.path = dataset, path

    @cached_property
    def _table(self) -> dict:
        data = json.loads(self.path.read_text())
        for version in VERSIONS:
            both = set(data[version]["train"]) & set(data[version]["val"])
            assert not both, f"official {version} splits overlap: {sorted(both)[:3]}"
        return data

    def check_version(self, version: str) -> str:
        if version not in VERSIONS:
            raise ValueError(f"{self.dataset} version {version!r} is not supported: use one of {', '.join(VERSIONS)} "
                             f"(v1.0-test has no annotations, so no flow labels)")
        return version

    def scene_names(self, version: str, split: str) -> list[str]:
        """Official scene names of ``split`` (train or val) of ``version``."""
        self.check_version(version)
        if split not in SPLITS:
            raise ValueError(f"{self.dataset} split {split!r}: use train or val")
        return list(self._table[version][split])

    def split_of(self, version: str) -> dict[str, str]:
        """scene name → its official split."""
        return {name: split for split in SPLITS for name in self.scene_names(version, split)}
