"""Argoverse 2 sensor logs: reading (pyarrow), map ground, GT flow labels equal to the official av2 loader."""
from __future__ import annotations

from deltaflow.data.av2.log import AV2Log, AV2LogError, Cuboids, LidarSweep
from deltaflow.data.ground.raster import HeightRaster
from deltaflow.data.av2.flow import AV2PairLabels, GTOptions, compute_flow_labels

__all__ = [
    "AV2Log", "AV2LogError", "Cuboids", "LidarSweep", "HeightRaster", "AV2PairLabels", "GTOptions",
    "compute_flow_labels",
]
