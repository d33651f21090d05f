"""Named simulation presets: LiDAR rigs resembling AV2's and a 64-beam unit, and small test worlds.

- ``av2``: two stacked 32-beam units (VLP-32C beam table), the lower one mounted upside down, as on
  the AV2 vehicle (mounting from the public calibration, rounded); 0.2° azimuth steps, ≈100k points per sweep (real AV2 sweeps: ≈100k).
- ``hdl64``: one 64-beam unit, −24.9° … +2° (HDL-64E-like), 0.17° azimuth steps.
- ``tiny``: a 16-beam unit and a short, sparse street: for unit tests and quick demos.
- ``waymo``: one 64-beam TOP unit like Waymo's (+2.4° … −17.6°, denser near the horizon; 2650
  columns, so its range image is 64 × 2650; 75 m range; mounting rounded): ``--format waymo``.
- ``os128``: one 128-beam unit like an Ouster OS1-128 (uniform ±22.5°, 1024 columns, 120 m), 1.9 m up.
- ``vlp16``: one 16-beam unit like a Velodyne VLP-16 (−15° … +15° every 2°, 0.2° steps, 100 m), 1.75 m up.
"""
from __future__ import annotations

import numpy as np

from deltaflow.sim.config import LidarConfig, LidarUnitConfig, SceneConfig, SimConfig

# VLP-32C vertical angles (degrees), laser 0..31.
VLP32C_ELEVATIONS_DEG = [
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333,
    1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0, 7.0, 4.667,
    -2.333, -2.0, 15.0, 10.333, -1.333,
]


def _av2_rig(azimuth_step_deg: float) -> list[LidarUnitConfig]:
    return [
        LidarUnitConfig(name="up_lidar", elevations_deg=VLP32C_ELEVATIONS_DEG, azimuth_step_deg=azimuth_step_deg,
                        first_laser_number=0, translation_m=(1.35, 0.0, 1.64), rpy_deg=(0.0, 0.0, -0.58)),
        LidarUnitConfig(name="down_lidar", elevations_deg=VLP32C_ELEVATIONS_DEG, azimuth_step_deg=azimuth_step_deg,
                        first_laser_number=32, translation_m=(1.347, 0.005, 1.525), rpy_deg=(179.94, -0.02, -11.56)),
    ]


def _presets() -> dict[str, SimConfig]:
    hdl64 = np.linspace(-24.9, 2.0, 64).round(3).tolist()
    waymo_top = (2.4 - 20.0 * np.linspace(0.0, 1.0, 64) ** 1.4).round(4).tolist()
    return {
        "av2": SimConfig(lidar=LidarConfig(units=_av2_rig(0.2))),
        "waymo": SimConfig(lidar=LidarConfig(units=[LidarUnitConfig(
            name="top_lidar", elevations_deg=waymo_top, azimuth_step_deg=360.0 / 2650,
            translation_m=(1.43, 0.0, 2.184), rpy_deg=(0.0, 0.0, -0.6))], max_range_m=75.0)),
        "hdl64": SimConfig(lidar=LidarConfig(units=[LidarUnitConfig(
            name="up_lidar", elevations_deg=hdl64, azimuth_step_deg=0.17, translation_m=(1.35, 0.0, 1.73))],
            max_range_m=120.0)),
        "os128": SimConfig(lidar=LidarConfig(units=[LidarUnitConfig(
            name="up_lidar", elevations_deg=np.linspace(22.5, -22.5, 128).round(4).tolist(),
            azimuth_step_deg=360.0 / 1024, translation_m=(0.0, 0.0, 1.9))], max_range_m=120.0)),
        "vlp16": SimConfig(lidar=LidarConfig(units=[LidarUnitConfig(
            name="up_lidar", elevations_deg=[float(e) for e in range(-15, 16, 2)], azimuth_step_deg=0.2,
            translation_m=(0.0, 0.0, 1.75))], max_range_m=100.0)),
        "tiny": SimConfig(
            lidar=LidarConfig(units=[LidarUnitConfig(
                name="up_lidar", elevations_deg=np.linspace(-20.0, 5.0, 16).round(3).tolist(), azimuth_step_deg=0.5)],
                max_range_m=80.0),
            scene=SceneConfig(road_margin_m=40.0, world_half_width_m=30.0, num_moving_vehicles=4,
                              num_parked_vehicles=3, num_pedestrians=4, num_crossing_pedestrians=1,
                              num_bicyclists=1, num_motorcyclists=1, num_wheeled_devices=1, num_static_objects=2),
        ),
    }


PRESETS = _presets()


def list_presets() -> list[str]:
    return sorted(PRESETS)


def get_preset(name: str) -> SimConfig:
    """A fresh copy of preset ``name`` (edit it freely)."""
    if name not in PRESETS:
        raise ValueError(f"unknown simulation preset {name!r}; available: {', '.join(list_presets())}")
    return PRESETS[name].model_copy(deep=True)
