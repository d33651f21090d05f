"""Validated settings of the synthetic world: LiDAR units, scene content and the whole simulation.

Strict pydantic models (an unknown key is an error), so presets in :mod:`deltaflow.sim.presets` and
user overrides are checked once, at construction.
"""
from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from deltaflow.config import StrictModel

# 10 Hz sweeps: the frame interval of every simulated log, exactly 100 ms (real AV2 jitters ±0.5 ms).
FRAME_INTERVAL_NS = 100_000_000


class LidarUnitConfig(StrictModel):
    """One rotating multi-beam unit. Angles in degrees, in the unit's own (sensor) frame."""

    name: str
    elevations_deg: list[float] = Field(min_length=1)   # one per beam, in firing (laser_number) order
    azimuth_step_deg: float = Field(gt=0.0, le=5.0)
    first_laser_number: int = Field(0, ge=0, le=255)    # AV2: 0 for up_lidar, 32 for down_lidar
    # ego_SE3_sensor as translation (m) + roll/pitch/yaw (deg, applied z·y·x)
    translation_m: tuple[float, float, float] = (1.35, 0.0, 1.64)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @field_validator("elevations_deg")
    @classmethod
    def _elevations_in_range(cls, v: list[float]) -> list[float]:
        if any(abs(e) >= 89.0 for e in v):
            raise ValueError("beam elevations must lie strictly within ±89°")
        return v

    @model_validator(mode="after")
    def _laser_numbers_fit(self) -> "LidarUnitConfig":
        if self.first_laser_number + len(self.elevations_deg) > 256:
            raise ValueError("laser_number is uint8: first_laser_number + number of beams must be ≤ 256")
        return self


class LidarConfig(StrictModel):
    units: list[LidarUnitConfig] = Field(min_length=1)
    min_range_m: float = Field(1.0, ge=0.0)
    max_range_m: float = Field(200.0, gt=0.0)
    range_noise_m: float = Field(0.02, ge=0.0)          # σ of the Gaussian range error
    range_noise_clip_m: float = Field(0.04, ge=0.0)     # the error is truncated here (keeps points inside padded boxes)
    dropout: float = Field(0.02, ge=0.0, lt=1.0)        # probability that a return is lost
    intensity_noise: float = Field(3.0, ge=0.0)
    # Rolling shutter: write each point's firing time to offset_ns and render moving agents at that time.
    # Off: instantaneous capture, offset_ns = 0 (then the GT flow of rigid agents is exact).
    motion_distortion: bool = False
    rotation_hz: float = Field(10.0, gt=0.0)


class SceneConfig(StrictModel):
    """Content of the procedural street (lengths in metres, speeds in m/s)."""

    ego_speed_mps: tuple[float, float] = (4.0, 12.0)
    ego_stop_prob: float = Field(0.2, ge=0.0, le=1.0)
    road_margin_m: float = Field(120.0, gt=10.0)        # street length before the ego start and after its end
    world_half_width_m: float = Field(45.0, gt=20.0)
    # Real AV2 egos pitch up to ±2.5° on hills; beyond 3 % a bus (upright, 0.3 m clearance) would
    # reach within a few cm of the road under its downhill end.
    max_slope: float = Field(0.025, ge=0.0, le=0.03)
    num_moving_vehicles: int = Field(10, ge=0)
    num_parked_vehicles: int = Field(8, ge=0)
    num_pedestrians: int = Field(10, ge=0)
    num_crossing_pedestrians: int = Field(3, ge=0)
    num_bicyclists: int = Field(3, ge=0)
    num_motorcyclists: int = Field(2, ge=0)
    num_wheeled_devices: int = Field(2, ge=0)
    num_static_objects: int = Field(6, ge=0)            # bollards and construction cones
    num_cross_vehicles: int = Field(2, ge=0)            # per intersection, on the cross street
    building_density: float = Field(0.85, ge=0.0, le=1.0)   # share of facade units that are built
    # Per log, a density factor drawn from this range scales traffic, pedestrians and street furniture
    # (and, less, the buildings): sparse suburbs to dense downtown streets.
    density_range: tuple[float, float] = (0.5, 1.4)
    intersection_spacing_m: tuple[float, float] = (70.0, 200.0)
    intersection_prob: float = Field(0.6, ge=0.0, le=1.0)
    # Road surface relief (world-fixed waves) in metres at most; small enough that no ground return
    # reaches an agent's annotation box (agents float ≥ 0.12 m, boxes reach 0.05 m below them).
    ground_relief_m: float = Field(0.03, ge=0.0, le=0.03)
    # Pitch and roll of the ego body (suspension), amplitude range in degrees; (0, 0) keeps it level.
    body_motion_deg: tuple[float, float] = (0.2, 0.5)
    pole_spacing_m: tuple[float, float] = (18.0, 30.0)
    sign_spacing_m: tuple[float, float] = (25.0, 60.0)
    clutter_spacing_m: tuple[float, float] = (8.0, 25.0)
    tree_spacing_m: tuple[float, float] = (12.0, 30.0)
    bush_spacing_m: tuple[float, float] = (20.0, 45.0)
    placement_tries: int = Field(60, ge=1)
    city_name: str = Field("SIM", pattern=r"^[A-Z]{3}$")

    @field_validator("ego_speed_mps", "pole_spacing_m", "sign_spacing_m", "clutter_spacing_m", "tree_spacing_m",
                     "bush_spacing_m", "density_range", "intersection_spacing_m", "body_motion_deg")
    @classmethod
    def _ordered_range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= v[0] <= v[1]:
            raise ValueError(f"a (low, high) range with 0 ≤ low ≤ high is required, got {v}")
        return v

    @model_validator(mode="after")
    def _spacings_positive(self) -> "SceneConfig":
        for name in ("pole_spacing_m", "sign_spacing_m", "clutter_spacing_m", "tree_spacing_m", "bush_spacing_m",
                     "density_range", "intersection_spacing_m"):
            if getattr(self, name)[0] <= 0.0:
                raise ValueError(f"{name}: the low end must be > 0")
        if self.intersection_spacing_m[0] < 40.0:
            raise ValueError("intersection_spacing_m: cross streets closer than 40 m would overlap")
        if self.body_motion_deg[1] > 3.0:
            raise ValueError("body_motion_deg: more than 3° of suspension pitch/roll is not a road vehicle")
        return self


class SimConfig(StrictModel):
    lidar: LidarConfig
    scene: SceneConfig = SceneConfig()
