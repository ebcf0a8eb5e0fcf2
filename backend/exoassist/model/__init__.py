"""The paper's model: parameters, Eqs. (5)-(17) as CasADi expressions, trajectories, the plant."""

from . import equations
from .numeric import OUTPUT_NAMES, check_trajectory, evaluate_geometry, outputs_function, param_vector
from .params import PARAM_NAMES, ParameterError, Parameters, default_parameters, load_parameters
from .plant import PlantState, SeaPlant
from .trajectory import (
    BUILTIN_TRAJECTORIES,
    Harmonic,
    HarmonicTrajectory,
    Trajectory,
    TrajectoryError,
    builtin_trajectory,
    harmonic_sum,
    traj_I,
    traj_II,
    traj_III,
)
from .trajectory_csv import CsvTrajectory, load_csv_trajectory

__all__ = [
    "BUILTIN_TRAJECTORIES",
    "OUTPUT_NAMES",
    "PARAM_NAMES",
    "CsvTrajectory",
    "Harmonic",
    "HarmonicTrajectory",
    "ParameterError",
    "Parameters",
    "PlantState",
    "SeaPlant",
    "Trajectory",
    "TrajectoryError",
    "builtin_trajectory",
    "check_trajectory",
    "default_parameters",
    "equations",
    "evaluate_geometry",
    "harmonic_sum",
    "load_csv_trajectory",
    "load_parameters",
    "outputs_function",
    "param_vector",
    "traj_I",
    "traj_II",
    "traj_III",
]
