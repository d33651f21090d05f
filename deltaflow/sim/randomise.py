"""Domain randomisation: every simulated log drawn with its own sensor and traffic, around a preset.

A model trained on one clean rig learns that rig: its beam pattern, its noise, its point density, its
mounting height, its street's mix of movers. Real scans differ in all of these, and a model that has
seen only one setting reads the differences as motion. ``DomainRandomisation.draw`` gives each log a
copy of the preset with, drawn uniformly within the ranges below:

* **beam dropout**: whole beams lost (a dead laser, or a rig with fewer beams) and random returns lost;
* **range noise**: the σ of the Gaussian range error (its clip stays the preset's, so that a point
  never leaves the padded box its label comes from);
* **point density**: the azimuth step scaled (a 512- or 2048-column mode of the same unit);
* **mounting height**: every unit moved up or down together (a car, a van, a robot);
* **moving-object mix**: the numbers of moving vehicles, pedestrians and wheeled VRUs scaled.

The draw is a pure function of the generator, so a log's setting is reproducible from its seed.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from deltaflow.config import StrictModel
from deltaflow.sim.config import SimConfig

_TRAFFIC = ("num_moving_vehicles", "num_cross_vehicles")
_PEOPLE = ("num_pedestrians", "num_crossing_pedestrians")
_VRU = ("num_bicyclists", "num_motorcyclists", "num_wheeled_devices")


def _ordered(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] > v[1]:
        raise ValueError(f"range {v}: the lower bound exceeds the upper")
    return v


class DomainRandomisation(StrictModel):
    """Ranges of the per-log draw (uniform; equal bounds fix a value)."""

    beam_dropout: tuple[float, float] = (0.0, 0.15)         # share of each unit's beams lost for the whole log
    return_dropout: tuple[float, float] = (0.0, 0.2)        # probability that a single return is lost
    range_noise_m: tuple[float, float] = (0.005, 0.03)      # σ of the range error
    density_scale: tuple[float, float] = (0.7, 1.4)         # azimuth columns × this
    mount_height_offset_m: tuple[float, float] = (-0.3, 0.4)
    traffic_scale: tuple[float, float] = (0.3, 1.8)         # moving and crossing vehicles
    people_scale: tuple[float, float] = (0.3, 2.0)          # pedestrians
    vru_scale: tuple[float, float] = (0.3, 2.0)             # bicyclists, motorcyclists, wheeled devices
    min_beams: int = Field(8, ge=1)                          # beam dropout keeps at least this many per unit

    _check = field_validator("beam_dropout", "return_dropout", "range_noise_m", "density_scale",
                             "mount_height_offset_m", "traffic_scale", "people_scale", "vru_scale")(_ordered)

    @field_validator("beam_dropout", "return_dropout")
    @classmethod
    def _share(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] < 0 or v[1] >= 1:
            raise ValueError(f"a dropout share must lie in [0, 1), got {v}")
        return v

    @field_validator("range_noise_m", "density_scale", "traffic_scale", "people_scale", "vru_scale")
    @classmethod
    def _non_negative(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] < 0:
            raise ValueError(f"must not be negative, got {v}")
        return v

    def draw(self, base: SimConfig, rng: np.random.Generator) -> SimConfig:
        """A copy of ``base`` with one setting drawn from the ranges (``base`` is not changed)."""
        cfg = base.model_copy(deep=True)

        def u(r: tuple[float, float]) -> float:
            return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])

        lidar = cfg.lidar
        lidar.dropout = u(self.return_dropout)
        lidar.range_noise_m = min(u(self.range_noise_m), lidar.range_noise_clip_m)
        density, dz, beam_loss = u(self.density_scale), u(self.mount_height_offset_m), u(self.beam_dropout)
        for unit in lidar.units:
            n = len(unit.elevations_deg)
            keep = max(min(self.min_beams, n), int(round(n * (1.0 - beam_loss))))
            if keep < n:   # which beams die is random; the rest keep their firing order
                alive = np.sort(rng.choice(n, keep, replace=False))
                unit.elevations_deg = [unit.elevations_deg[i] for i in alive]
            unit.azimuth_step_deg = min(5.0, unit.azimuth_step_deg / max(density, 1e-3))
            x, y, z = unit.translation_m
            unit.translation_m = (x, y, z + dz)
        scene = cfg.scene
        for names, r in ((_TRAFFIC, self.traffic_scale), (_PEOPLE, self.people_scale), (_VRU, self.vru_scale)):
            s = u(r)
            for name in names:
                setattr(scene, name, int(round(getattr(scene, name) * s)))
        return SimConfig.model_validate(cfg.model_dump())
