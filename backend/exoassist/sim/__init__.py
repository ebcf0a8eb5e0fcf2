"""The closed loop and what is measured on it."""

from .columns import COLUMNS, INDEX, UNITS
from .simulation import Simulation, SimulationConfig, SimulationError, TrajectoryPreview

__all__ = ["COLUMNS", "INDEX", "UNITS", "Simulation", "SimulationConfig", "SimulationError", "TrajectoryPreview"]
