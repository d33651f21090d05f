"""The configurations of the published reference (OpenSceneFlow) checkpoints, so that a preset can say
which released weights it matches (``deltaflow info``). The weights themselves are not bundled: load the
downloaded ``.ckpt`` with ``deltaflow.load(path)``."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class PublishedConfig:
    name: str
    fields: dict[str, Any]     # model-config fields that define it (everything else may differ)


PUBLISHED = [
    PublishedConfig("DeltaFlow AV2 leaderboard (5 frames, 0.15 m voxels, 512×512×40)", {
        "name": "deltaflow", "voxel_size": (0.15, 0.15, 0.15), "point_cloud_range": (-38.4, -38.4, -3.0, 38.4, 38.4, 3.0),
        "num_frames": 5, "decay_factor": 0.4, "planes": (16, 32, 64, 128, 256, 256, 128, 64, 32, 16),
        "num_layer": (2,) * 9, "decoder": "mlp"}),
    PublishedConfig("DeltaFlow local grid (the paper's Waymo runs and ablations; 5 frames, 0.2 m, 512×512×32)", {
        "name": "deltaflow", "voxel_size": (0.2, 0.2, 0.2), "point_cloud_range": (-51.2, -51.2, -3.2, 51.2, 51.2, 3.2),
        "num_frames": 5, "decay_factor": 0.4, "planes": (16, 32, 64, 128, 256, 256, 128, 64, 32, 16),
        "num_layer": (2,) * 9, "decoder": "mlp"}),
    PublishedConfig("Flow4D AV2 (5 frames, 0.2 m, 512×512×32)", {
        "name": "flow4d", "voxel_size": (0.2, 0.2, 0.2), "point_cloud_range": (-51.2, -51.2, -3.2, 51.2, 51.2, 3.2),
        "num_frames": 5, "model_size": 16}),
    PublishedConfig("DeFlow / SeFlow AV2 (2 frames, 0.2 m pillars, 512×512, GRU ×4)", {
        "name": "deflow", "voxel_size": (0.2, 0.2, 6.0), "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        "num_frames": 2, "num_iters": 4}),
    PublishedConfig("FastFlow3D / ZeroFlow AV2 (2 frames, 0.2 m pillars, 512×512)", {
        "name": "fastflow3d", "voxel_size": (0.2, 0.2, 6.0), "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        "num_frames": 2}),
]


def published_matches(config) -> list[str]:
    """Names of the published reference checkpoint configurations that ``config`` (a model config) equals."""
    def same(a, b) -> bool:
        if isinstance(b, tuple):
            return isinstance(a, (tuple, list)) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        if isinstance(b, float):
            return isinstance(a, (int, float)) and abs(a - b) < 1e-9
        return a == b

    return [p.name for p in PUBLISHED if all(same(getattr(config, k, None), v) for k, v in p.fields.items())]
