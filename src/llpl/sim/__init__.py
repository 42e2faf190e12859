"""Simulation: sensors, the one rollout loop, metrics, drivers and the Gymnasium environment."""

from llpl.sim.rollout import RolloutResult, Simulation, rollout
from llpl.sim.sensors import SensorConfig

__all__ = ["RolloutResult", "Simulation", "rollout", "SensorConfig"]
