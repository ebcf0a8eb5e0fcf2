"""One closed-loop run described by a picklable value, so runs can go to worker processes.

Used by the command line (``simulate``), the ISE tuner and ``reproduce``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..control.base import make_controller
from ..model.params import Parameters
from ..model.trajectory import Trajectory
from .simulation import Simulation, SimulationConfig

FloatArray = NDArray[np.float64]

#: Longest run [s] the command line and the tuner accept (10 min of simulated time).
MAX_DURATION = 600.0


@dataclass(frozen=True)
class RunSpec:
    """A complete run: controller name and config overrides, true parameters and mismatch,
    trajectory, alpha in [0, 1], duration [s] and control period [s]."""

    controller: str
    params: Parameters
    trajectory: Trajectory
    alpha: float
    duration: float
    control_period: float = 0.005
    controller_config: Mapping[str, Any] = field(default_factory=dict)
    mismatch: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        d = self.duration
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or not 0 < d <= MAX_DURATION:
            raise ValueError(f"duration must lie in (0, {MAX_DURATION:g}] s, got {d!r}")

    @property
    def n_rows(self) -> int:
        """Rows the run produces: round(duration / control_period)."""
        return round(self.duration / self.control_period)

    def with_config(self, config: Mapping[str, Any]) -> RunSpec:
        """The same run with other controller config overrides."""
        return replace(self, controller_config=dict(config))


def build_simulation(spec: RunSpec) -> Simulation:
    """A set-up :class:`Simulation` for ``spec`` (controller built, trajectory checked over the run).

    Raises ControllerError (bad config), ValueError (bad alpha/period), TrajectoryError.
    """
    controller = make_controller(spec.controller, spec.controller_config)
    cfg = SimulationConfig(params=spec.params, trajectory=spec.trajectory, alpha=spec.alpha,
                           control_period=spec.control_period, mismatch=dict(spec.mismatch))
    sim = Simulation(cfg, controller)
    sim.setup(check_duration=max(spec.duration, spec.control_period))
    return sim


def run(spec: RunSpec) -> FloatArray:
    """Rows (n_rows, len(COLUMNS)) of the run."""
    return build_simulation(spec).run(spec.duration)
