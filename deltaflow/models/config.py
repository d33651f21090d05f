"""Configuration shared by the models; each model's own config sits with its model.

``EgoCompensatedConfig``: how a model applies ego motion (every model moves frames into the ego frame of
P_t). ``GridConfig``: the voxel grid of every voxel-based model.
"""
from __future__ import annotations

from typing import ClassVar

from pydantic import Field, model_validator

from deltaflow.config import StrictModel
from deltaflow.geometry import EgoPrecision


class EgoCompensatedConfig(StrictModel):
    ego_precision: EgoPrecision = Field(
        "float64",
        description=(
            "float64: ego motion computed and applied in float64 (exact; the default). reference: the "
            "reference's float32 arithmetic in its order of operations (transform rounded to float32, "
            "p @ R.T + t in float32), so that published weights give the reference's flow on every point, "
            "including points that float64 puts in a neighbouring voxel"
        ),
    )


class GridConfig(EgoCompensatedConfig):
    """Voxel grid shared by every voxel-based model: c = floor((p − min) / voxel), kept iff 0 ≤ c < grid."""

    voxel_size: tuple[float, float, float] = (0.2, 0.2, 0.2)
    point_cloud_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -3.2, 51.2, 51.2, 3.2)
    # Fewest cells per axis (x, y, z) a model accepts; pillar models set z to 1 (one voxel spans the range).
    min_cells: ClassVar[tuple[int, int, int]] = (2, 2, 2)

    @property
    def grid_size(self) -> tuple[int, int, int]:
        lo, hi = self.point_cloud_range[:3], self.point_cloud_range[3:]
        return tuple(int(round((h - l) / v)) for l, h, v in zip(lo, hi, self.voxel_size))  # type: ignore[return-value]

    @model_validator(mode="after")
    def _check_grid(self):
        lo, hi = self.point_cloud_range[:3], self.point_cloud_range[3:]
        for axis, l, h, v, fewest in zip("xyz", lo, hi, self.voxel_size, self.min_cells):
            if v <= 0:
                raise ValueError(f"voxel_size on {axis} must be > 0, got {v}")
            if h <= l:
                raise ValueError(f"point_cloud_range: max {axis} ({h}) must exceed min {axis} ({l})")
            cells = (h - l) / v
            if abs(cells - round(cells)) > 1e-6 * max(1.0, cells):
                raise ValueError(
                    f"point_cloud_range extent on {axis} ({h - l:g} m) is not a whole number of voxels of "
                    f"{v:g} m ({cells:.4f}); change the range or the voxel size"
                )
            if round(cells) < fewest:
                raise ValueError(
                    f"voxel_size {v:g} m gives {round(cells)} cell on {axis} over {h - l:g} m; the "
                    f"U-Net needs at least {fewest}: use a smaller voxel or a larger range"
                )
        return self


# The reference ΔFlow/Flow4D constructors' defaults, used when a checkpoint's config leaves them out.
REFERENCE_VOXEL_SIZE = (0.2, 0.2, 0.2)
REFERENCE_RANGE = (-51.2, -51.2, -2.2, 51.2, 51.2, 4.2)


def reference_grid_fields(target: dict, cfg: dict) -> dict:
    """``voxel_size`` and ``point_cloud_range`` of a reference ``cfg.model.target``: the target's, else the
    run cfg's, else the reference constructor's defaults."""
    return {"voxel_size": list(target.get("voxel_size", cfg.get("voxel_size", REFERENCE_VOXEL_SIZE))),
            "point_cloud_range": list(target.get("point_cloud_range", cfg.get("point_cloud_range", REFERENCE_RANGE)))}


def check_reference_grid(grid_feature_size, fields: dict) -> tuple[int, int, int]:
    """Our grid (cells on x, y, z) of ``fields``; a ValueError when the reference's ``grid_feature_size``,
    which sizes its sparse tensor whatever the range, disagrees with it."""
    ours = GridConfig(**fields).grid_size
    if grid_feature_size is not None and tuple(int(g) for g in grid_feature_size) != tuple(ours):
        raise ValueError(f"grid_feature_size {list(grid_feature_size)} disagrees with range/voxel size (grid "
                         f"{list(ours)}): the reference model would index outside its own sparse tensor")
    return ours
