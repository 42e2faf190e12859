"""The plant: CommonRoad vehicle models compiled with numba, parameters, actuator, integrator."""

from llpl.vehicle.models import MODELS, Model, get_model
from llpl.vehicle.params import VEHICLES, Vehicle, load_vehicle

__all__ = ["VEHICLES", "Vehicle", "load_vehicle", "MODELS", "Model", "get_model"]
