"""The closed loop: prescribed arm motion, the SEA plant and one force controller.

A :class:`Simulation` has the same life as its parts: configure, :meth:`setup`,
:meth:`reset`, then :meth:`make_step` once per control period, each returning one row
of :data:`COLUMNS`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..control.base import ControlContext, Controller, clip
from ..model.numeric import check_trajectory, outputs_function, param_vector, reference_function
from ..model.params import Parameters
from ..model.plant import DEFAULT_SUBSTEP, SeaPlant
from ..model.trajectory import Trajectory
from .columns import COLUMNS

FloatArray = NDArray[np.float64]

#: Longest span [s] over which a live trajectory is checked for a vanishing moment arm.
CHECK_HORIZON = 120.0


class SimulationError(RuntimeError):
    """The simulation diverged (a non-finite state or force)."""


@dataclass
class SimulationConfig:
    """Everything but the controller: true parameters, mismatch, motion, assistance.

    alpha in [0, 1]; control_period [s]; mismatch maps parameter names to relative errors e
    (estimated = true * (1 + e)).
    """

    params: Parameters
    trajectory: Trajectory
    alpha: float = 0.5
    control_period: float = 0.005
    mismatch: Mapping[str, float] = field(default_factory=dict)
    max_substep: float = DEFAULT_SUBSTEP

    def __post_init__(self) -> None:
        if isinstance(self.alpha, bool) or not isinstance(self.alpha, (int, float)) or not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {self.alpha!r}")
        cp = self.control_period
        if isinstance(cp, bool) or not isinstance(cp, (int, float)) or not math.isfinite(cp) or not 1e-3 <= cp <= 0.1:
            raise ValueError(f"control period must lie in [0.001, 0.1] s, got {cp!r}")

    @property
    def params_est(self) -> Parameters:
        return self.params.with_mismatch(self.mismatch)


class TrajectoryPreview:
    """The planned motion ahead and its F_sr (Eq. 13 with the estimated parameters)."""

    def __init__(self, trajectory: Trajectory, alpha: float, params_est: Parameters) -> None:
        self.trajectory = trajectory
        self.alpha = alpha
        self._pe = param_vector(params_est)
        self._maps: dict[int, object] = {}

    def sample(self, times: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        phi, dphi, ddphi = self.trajectory.evaluate(times)
        n = phi.size
        f = self._maps.get(n)
        if f is None:
            f = self._maps[n] = reference_function().map(n)
        F_sr = np.asarray(f(phi.reshape(1, -1), dphi.reshape(1, -1), ddphi.reshape(1, -1), self.alpha, self._pe)).ravel()  # type: ignore[operator]
        return phi, dphi, ddphi, F_sr


class Simulation:
    """One closed-loop run of the assistive strategy."""

    def __init__(self, config: SimulationConfig, controller: Controller) -> None:
        self.config = config
        self.controller = controller
        self.plant = SeaPlant(config.params, config.control_period, config.max_substep)
        self._outputs = outputs_function()
        self._p_true = param_vector(config.params)
        self._p_est = param_vector(config.params_est)
        self.k = 0
        self.F_m_prev = 0.0
        self._ready = False

    @property
    def t(self) -> float:
        """Simulation time of the next row [s]."""
        return self.k * self.config.control_period

    def setup(self, check_duration: float = CHECK_HORIZON) -> None:
        """Check the trajectory against the geometry, build the plant and the controller."""
        check_trajectory(self.config.trajectory, self.config.params, check_duration)
        check_trajectory(self.config.trajectory, self.config.params_est, check_duration)
        self.plant.setup()
        self.controller.setup(ControlContext(self.config.params_est, self.config.control_period))
        self._ready = True
        self.reset()

    def reset(self) -> None:
        """Back to t = 0 with the spring unloaded."""
        phi, dphi, _ = self.config.trajectory.evaluate(np.array([0.0]))
        self.plant.reset(float(phi[0]), float(dphi[0]))
        self.controller.reset()
        self.k = 0
        self.F_m_prev = 0.0
        self.preview = TrajectoryPreview(self.config.trajectory, self.config.alpha, self.config.params_est)

    def set_alpha(self, alpha: float) -> None:
        """Change the assistance coefficient from the next step on."""
        self.config.alpha = alpha
        SimulationConfig.__post_init__(self.config)
        self.preview = TrajectoryPreview(self.config.trajectory, alpha, self.config.params_est)

    def make_step(self) -> FloatArray:
        """Measure, control, advance one period; return the row for t_k (see COLUMNS)."""
        if not self._ready:
            self.setup()
        cfg = self.config
        T = cfg.control_period
        t = self.k * T
        times = t + np.concatenate(([0.0], self.plant.substep_offsets))
        phi_all, dphi_all, ddphi_all = cfg.trajectory.evaluate(times)
        phi, dphi, ddphi = float(phi_all[0]), float(dphi_all[0]), float(ddphi_all[0])
        st = self.plant.state
        F_s, F_sr, tau_req, tau_e, tau_h, _, _ = (
            float(v) for v in self._outputs(phi, dphi, ddphi, st.y_m, st.dy_m, cfg.alpha, self._p_true, self._p_est)
        )
        obs_kwargs = dict(k=self.k, t=t, y_m=st.y_m, dy_m=st.dy_m, phi=phi, dphi=dphi, ddphi=ddphi,
                          F_s=F_s, F_sr=F_sr, alpha=cfg.alpha, F_m_prev=self.F_m_prev, preview=self.preview)
        from ..control.base import Observation

        assert self.controller.ctx is not None
        F_m = clip(float(self.controller.make_step(Observation(**obs_kwargs))), self.controller.ctx)
        row = np.array([t, phi, dphi, ddphi, st.y_m, st.dy_m, F_m, F_s, F_sr, F_sr - F_s, tau_req, tau_e, tau_h])
        if not np.all(np.isfinite(row)):
            raise SimulationError(f"non-finite value at t = {t:.3f} s: " + ", ".join(
                f"{c}={v}" for c, v in zip(COLUMNS, row, strict=True) if not math.isfinite(v)))
        self.plant.make_step(F_m, phi_all[1:], dphi_all[1:])
        self.F_m_prev = F_m
        self.k += 1
        return row

    def run(self, duration: float) -> FloatArray:
        """Rows for t = 0, T, ... < duration [s], as an (n, len(COLUMNS)) array."""
        n = int(round(duration / self.config.control_period))
        if not self._ready:
            self.setup(check_duration=max(duration, 1e-3))
        out = np.empty((n, len(COLUMNS)))
        for i in range(n):
            out[i] = self.make_step()
        return out
