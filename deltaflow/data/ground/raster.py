"""Map ground: a ground-height raster with its world → raster Sim(2), for logs that ship one.

A point is ground when |z − h| ≤ threshold or z < h, with h the raster height under the point, all in
the raster's world frame; points outside the raster (h = NaN) are not ground. Two layouts, whose cell
lookups differ only in how a position snaps to a cell (each matches its reference bit for bit):

* AV2 (SPEC §5): ``map/*_ground_height_surface____*.npy`` + ``*___img_Sim2_city.json``, 0.3 m cells; the
  cell index is truncated, as av2's ``Sim2.transform_from`` + ``astype(int64)``.
* ZeroFlow's Waymo rasters: ``<maps>/<segment>/ground_height.npy`` + ``se2.json``; the index is rounded.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

GROUND_THRESHOLD_M = 0.3


class MapError(ValueError):
    """An unreadable or inconsistent map folder."""


@dataclass
class HeightRaster:
    height: np.ndarray            # (H, W) float64 ground height in the world frame (NaN = unknown), rows = y
    R: np.ndarray                 # (2, 2) Sim(2) rotation, raster_Sim2_world
    t: np.ndarray                 # (2,)
    s: float                      # scale: raster cells per metre
    rounded: bool = False         # snap to the nearest cell (ZeroFlow) instead of truncating (AV2)

    def cell_columns(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) int64 column and (N,) row of each point's cell, computed one axis at a time (1-D arrays:
        several times faster than (N, 2) broadcasts, and the same arithmetic)."""
        x, y = points_world[:, 0], points_world[:, 1]
        if self.rounded:
            return tuple(np.round((x * self.R[k, 0] + y * self.R[k, 1] + self.t[k]) * self.s).astype(np.int64)
                         for k in (0, 1))
        xy = points_world[:, :2] @ self.R.T    # the BLAS product (its fused multiply-adds) av2's arithmetic has
        return tuple(((xy[:, k] + self.t[k]) * self.s).astype(np.int64) for k in (0, 1))

    def cells(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 2) int64 column, row of each point's cell."""
        return np.stack(self.cell_columns(points_world), axis=1)

    def height_at(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) float64 raster height under each world-frame point; NaN outside the raster."""
        col, row = self.cell_columns(points_world)
        H, W = self.height.shape
        inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
        h = np.full(len(points_world), np.nan)
        h[inside] = self.height.ravel()[row[inside] * W + col[inside]]
        return h

    def ground_mask(self, points_world: np.ndarray, threshold_m: float = GROUND_THRESHOLD_M) -> np.ndarray:
        dz = points_world[:, 2] - self.height_at(points_world)
        with np.errstate(invalid="ignore"):
            return (np.abs(dz) <= threshold_m) | (dz < 0)

    @classmethod
    def from_av2_map_dir(cls, map_dir: str | Path, log_id: str = "") -> "HeightRaster":
        map_dir = Path(map_dir)
        where = f"log {log_id}: " if log_id else ""
        npys = sorted(map_dir.glob("*_ground_height_surface____*.npy"))
        sims = sorted(map_dir.glob("*___img_Sim2_city.json"))
        if len(npys) != 1 or len(sims) != 1:
            raise MapError(
                f"{where}map folder {map_dir} must hold exactly one *_ground_height_surface____*.npy and one "
                f"*___img_Sim2_city.json (found {len(npys)} and {len(sims)})"
            )
        try:
            raster = np.load(npys[0], allow_pickle=False)
        except Exception as err:
            raise MapError(f"{where}cannot read ground-height raster {npys[0]}: {err}") from None
        if raster.ndim != 2 or not np.issubdtype(raster.dtype, np.floating):
            raise MapError(f"{where}ground-height raster {npys[0]} must be a 2-D float array, got {raster.dtype} {raster.shape}")
        try:
            data = json.loads(sims[0].read_text())
            R = np.array(data["R"], dtype=np.float64).reshape(2, 2)
            t = np.array(data["t"], dtype=np.float64).reshape(2)
            s = float(data["s"])
        except Exception as err:
            raise MapError(f"{where}cannot read Sim(2) file {sims[0]} (keys R, t, s): {err}") from None
        if s == 0.0 or not (np.isfinite(R).all() and np.isfinite(t).all() and np.isfinite(s)):
            raise MapError(f"{where}Sim(2) file {sims[0]} has a zero or non-finite field")
        # Stored as float16; av2 casts it to float64 before the comparison.
        return cls(raster.astype(np.float64), R, t, s)

    @classmethod
    def from_zeroflow_dir(cls, folder: Path, error: type[ValueError] = MapError) -> "HeightRaster":
        try:
            heights = np.load(folder / "ground_height.npy")
            se2 = json.loads((folder / "se2.json").read_text())
            return cls(heights.astype(np.float64), np.asarray(se2["R"], dtype=np.float64).reshape(2, 2),
                       np.asarray(se2["t"], dtype=np.float64).reshape(2), float(se2["s"]), rounded=True)
        except (OSError, ValueError, KeyError) as err:
            raise error(f"{folder}: unreadable ground raster (ground_height.npy + se2.json with R, t, s): "
                        f"{type(err).__name__}: {err}") from None
