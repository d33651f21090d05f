"""Configuration shared by the models; each model's own config sits with its network.

``ModelConfig``: what every model config has, ``num_frames`` (declared and validated here only; a model
sets its default and, where it takes no other, its exact number of frames as class variables).
``EgoCompensatedConfig``: how a model applies ego motion (every model moves frames into the ego frame of
P_t). ``PointRangeConfig``: the point box of the point-based methods (NSFP, FastNSF, ICP-Flow).
``GridConfig``: the voxel grid of every voxel-based model.
"""
from __future__ import annotations

from typing import Any, ClassVar

from pydantic import Field, model_validator

from deltaflow.config import StrictModel
from deltaflow.geometry import EgoPrecision


class ModelConfig(StrictModel):
    """Base of every model config: ``num_frames``. (Each model's config adds ``name``, a ``Literal`` whose
    default is the registry key.)"""

    num_frames: int = Field(description="frames the model takes, oldest → newest (P_t last); ≥ 2, the model's "
                                        "default when left out")
    # A model's default number of frames, and the one number it takes where it has no choice (2: exactly
    # P_t−1 and P_t; DeFlow++: 3).
    default_num_frames: ClassVar[int] = 2
    exact_num_frames: ClassVar[int | None] = None

    @model_validator(mode="before")
    @classmethod
    def _default_num_frames(cls, data: Any) -> Any:
        if isinstance(data, dict) and "num_frames" not in data:
            return {**data, "num_frames": cls.default_num_frames}
        return data

    @model_validator(mode="after")
    def _check_num_frames(self):
        exact = self.exact_num_frames
        if exact is not None and self.num_frames != exact:
            raise ValueError(f"{getattr(self, 'name', 'this model')} is a {exact_frames_words(exact)}: "
                             f"num_frames must be {exact}, got {self.num_frames}; use deltaflow or flow4d for "
                             f"other histories")
        if self.num_frames < 2:
            raise ValueError(f"num_frames must be ≥ 2 (P_t−1 and P_t), got {self.num_frames}")
        return self


def exact_frames_words(n: int) -> str:
    """'two-frame method (P_t−1, P_t)', 'three-frame method (P_t−2, P_t−1, P_t)', …"""
    names = ", ".join(f"P_t−{k}" for k in range(n - 1, 0, -1)) + ", P_t"
    word = {2: "two", 3: "three"}.get(n, str(n))
    return f"{word}-frame method ({names})"


class EgoCompensatedConfig(ModelConfig):
    ego_precision: EgoPrecision = Field(
        "float64",
        description=(
            "float64: ego motion computed and applied in float64 (exact; the default). reference: the "
            "reference's float32 arithmetic in its order of operations (transform rounded to float32, "
            "p @ R.T + t in float32), so that published weights give the reference's flow on every point, "
            "including points that float64 puts in a neighbouring voxel"
        ),
    )


class PointRangeConfig(EgoCompensatedConfig):
    """The box of points a point-based method (no voxel grid) works on; points outside get ego flow.
    Inclusive on both ends, as the references' range filters."""

    point_cloud_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)

    @model_validator(mode="after")
    def _check_range(self):
        lo, hi = self.point_cloud_range[:3], self.point_cloud_range[3:]
        for axis, l, h in zip("xyz", lo, hi):
            if h <= l:
                raise ValueError(f"point_cloud_range: max {axis} ({h}) must exceed min {axis} ({l})")
        return self

    def in_range(self, points):
        """(N,) bool: the rows of the (N, 3) tensor ``points`` inside the box, both ends included."""
        import torch

        r = torch.tensor(self.point_cloud_range, dtype=points.dtype, device=points.device)
        return ((points >= r[:3]) & (points <= r[3:])).all(dim=1)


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
