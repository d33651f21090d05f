"""Synthetic LiDAR world written in the Argoverse 2 sensor-log layout (10 Hz; see ``simulate_dataset``)."""
from deltaflow.sim.config import FRAME_INTERVAL_NS, LidarConfig, LidarUnitConfig, SceneConfig, SimConfig
from deltaflow.sim.presets import get_preset, list_presets
from deltaflow.sim.simulate import simulate_dataset, simulate_log
from deltaflow.sim.simulated_log import SimulatedLog

__all__ = [
    "FRAME_INTERVAL_NS", "LidarConfig", "LidarUnitConfig", "SceneConfig", "SimConfig", "SimulatedLog",
    "get_preset", "list_presets", "simulate_dataset", "simulate_log",
]
