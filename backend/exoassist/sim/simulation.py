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

from ..control.base import ControlContext, Controller, Observation
from ..model.compiled import FastFunction, compile_function
from ..model.numeric import check_trajectory, param_vector, reference_function
from ..model.params import Parameters
from ..model.plant import (
    DEFAULT_SUBSTEP,
    SeaPlant,
    harmonic_coefficients,
    harmonic_count,
    measure_function,
    motion_function,
    period_function,
)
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


class MotionSampler:
    """phi [rad], phi' [rad/s], phi'' [rad/s^2] of a trajectory at ``t + offsets``, into fixed buffers.

    :meth:`sample` writes :attr:`phi`, :attr:`dphi`, :attr:`ddphi` in place (the same arrays every
    call, so a caller may hand them straight to a compiled function).  Harmonic trajectories are
    evaluated by one compiled call; any other trajectory by its own ``evaluate``.
    """

    def __init__(self, trajectory: Trajectory, offsets: FloatArray) -> None:
        self.trajectory = trajectory
        self.offsets = np.array(offsets, dtype=float)
        n = self.offsets.size
        coeffs = harmonic_coefficients(trajectory)
        n_harm = harmonic_count(trajectory)
        self._fast: FastFunction | None = None
        if coeffs is not None and n_harm is not None:
            self._fast = compile_function(motion_function(n, n_harm))
            self._fast.input("offsets")[:] = self.offsets
            self._fast.input("coeffs")[:] = coeffs
            self._t0 = self._fast.input("t0")
            self.phi, self.dphi, self.ddphi = self._fast.outputs
        else:
            self.phi, self.dphi, self.ddphi = np.zeros(n), np.zeros(n), np.zeros(n)

    def sample(self, t: float) -> None:
        """Fill the buffers with the motion at ``t + offsets`` [s]."""
        if self._fast is not None:
            self._t0[0] = t
            self._fast.call()
        else:
            phi, dphi, ddphi = self.trajectory.evaluate(t + self.offsets)
            self.phi[:] = phi
            self.dphi[:] = dphi
            self.ddphi[:] = ddphi


class TrajectoryPreview:
    """The planned motion ahead and its F_sr (Eq. 13 with the estimated parameters)."""

    def __init__(self, trajectory: Trajectory, alpha: float, params_est: Parameters) -> None:
        self.trajectory = trajectory
        self.alpha = alpha
        self._pe = param_vector(params_est)
        self._maps: dict[int, object] = {}
        self._samplers: dict[bytes, MotionSampler] = {}

    def sample(self, times: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        phi, dphi, ddphi = self.trajectory.evaluate(times)
        n = phi.size
        f = self._maps.get(n)
        if f is None:
            f = self._maps[n] = reference_function().map(n)
        F_sr = np.asarray(f(phi.reshape(1, -1), dphi.reshape(1, -1), ddphi.reshape(1, -1), self.alpha, self._pe)).ravel()  # type: ignore[operator]
        return phi, dphi, ddphi, F_sr

    def motion_sampler(self, offsets: FloatArray) -> MotionSampler:
        """A (cached) :class:`MotionSampler` of the planned motion at ``t + offsets``; F_sr is Eq. (13) of it."""
        key = np.asarray(offsets, dtype=float).tobytes()
        s = self._samplers.get(key)
        if s is None:
            s = self._samplers[key] = MotionSampler(self.trajectory, np.asarray(offsets, dtype=float))
        return s


class Simulation:
    """One closed-loop run of the assistive strategy.

    Speed: the plant side of a period (the prescribed motion at the plant's sub-steps, the plant
    step, and the measured row of the next sample) is one compiled call, made at the end of each
    :meth:`make_step`; the row of sample k is therefore ready before the controller runs.
    """

    def __init__(self, config: SimulationConfig, controller: Controller) -> None:
        self.config = config
        self.controller = controller
        self.plant = SeaPlant(config.params, config.control_period, config.max_substep)
        self._p_true = param_vector(config.params)
        self._p_est = param_vector(config.params_est)
        self._coeffs = harmonic_coefficients(config.trajectory)
        self._period: FastFunction | None = None
        self._measure: FastFunction | None = None
        self._row: list[float] = [0.0] * len(COLUMNS)
        self._check = 0.0
        self._deflection = 0.0
        #: The spring cannot be compressed or stretched by more than the whole linkage [m].
        self._max_deflection = config.params.d_1 + config.params.d_2
        self._times = np.zeros(self.plant.n_sub + 1)
        self.k = 0
        self.F_m_prev = 0.0
        self._ready = False
        self.preview = TrajectoryPreview(config.trajectory, config.alpha, config.params_est)

    @property
    def t(self) -> float:
        """Simulation time of the next row [s]."""
        return self.k * self.config.control_period

    def setup(self, check_duration: float = CHECK_HORIZON) -> None:
        """Check the trajectory against the geometry, build the plant and the controller."""
        check_trajectory(self.config.trajectory, self.config.params, check_duration)
        if not np.array_equal(self._p_est, self._p_true):  # the same check again would change nothing
            check_trajectory(self.config.trajectory, self.config.params_est, check_duration)
        self.plant.setup()
        n_harm = harmonic_count(self.config.trajectory) if self._coeffs is not None else None
        self._period = compile_function(period_function(self.plant.n_sub, self.plant.h, n_harm))
        self._measure = compile_function(measure_function(n_harm))
        for f in (self._period, self._measure):
            f.input("p_true")[:] = self._p_true
            f.input("p_est")[:] = self._p_est
            if self._coeffs is not None:
                f.input("motion")[:] = self._coeffs
        self._set_alpha_inputs()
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
        if self.preview.trajectory is not self.config.trajectory:
            self.preview = TrajectoryPreview(self.config.trajectory, self.config.alpha, self.config.params_est)
        self.preview.alpha = self.config.alpha
        prepare = getattr(self.controller, "prepare_preview", None)
        if prepare is not None:  # e.g. the NMPC builds its fast preview sampler now, not in the first step
            prepare(self.preview)
        if self._ready:
            self._measure_now()

    def set_alpha(self, alpha: float) -> None:
        """Change the assistance coefficient from the next step on."""
        old = self.config.alpha
        self.config.alpha = alpha
        try:
            SimulationConfig.__post_init__(self.config)
        except ValueError:
            self.config.alpha = old
            raise
        self.preview.alpha = alpha
        if self._ready:
            self._set_alpha_inputs()
            self._measure_now()

    def _set_alpha_inputs(self) -> None:
        for f in (self._period, self._measure):
            if f is not None:
                f.input("alpha")[0] = self.config.alpha

    def _measure_now(self) -> None:
        """The row of the current sample from the plant state (after a reset or an alpha change)."""
        f = self._measure
        assert f is not None
        t = self.k * self.config.control_period
        f.input("t")[0] = t
        f.input("x")[:] = self.plant._x
        if self._coeffs is None:
            phi, dphi, ddphi = self.config.trajectory.evaluate(np.array([t]))
            f.input("motion")[:] = [phi[0], dphi[0], ddphi[0]]
        f.call()
        self._row = f.outputs[0].tolist()
        self._check = float(f.outputs[1][0])
        self._deflection = float(f.outputs[2][0])

    def make_step(self) -> FloatArray:
        """Measure, control, advance one period; return the row for t_k (see COLUMNS)."""
        if not self._ready:
            self.setup()
        row = self._row
        ctrl = self.controller
        ctx = ctrl.ctx
        assert ctx is not None
        obs = Observation(k=self.k, t=row[0], y_m=row[4], dy_m=row[5], phi=row[1], dphi=row[2], ddphi=row[3],
                          F_s=row[7], F_sr=row[8], alpha=self.config.alpha, F_m_prev=self.F_m_prev,
                          preview=self.preview)
        F_m = float(ctrl.make_step(obs))
        F_m = min(max(F_m, ctx.F_m_min), ctx.F_m_max) if F_m == F_m else F_m
        out = np.array(row)
        out[6] = F_m
        if not math.isfinite(self._check + F_m):
            raise SimulationError(f"non-finite value at t = {row[0]:.3f} s: " + ", ".join(
                f"{c}={v}" for c, v in zip(COLUMNS, out, strict=True) if not math.isfinite(v)))
        if abs(self._deflection) > self._max_deflection:
            raise SimulationError(
                f"spring deflection y_m - Delta L_s = {self._deflection:.4g} m at t = {row[0]:.3f} s is beyond the "
                f"physical limit of {self._max_deflection:.4g} m (the linkage length d_1 + d_2)")
        self._advance(F_m)
        self.F_m_prev = F_m
        self.k += 1
        return out

    def _advance(self, F_m: float) -> None:
        """Plant from t_k to t_k+1 with F_m held, then the row of t_k+1 (one compiled call)."""
        f = self._period
        assert f is not None
        T = self.config.control_period
        t, x, fm, motion = f.inputs[0], f.inputs[2], f.inputs[3], f.inputs[7]
        t[0] = self.k * T
        f.inputs[1][0] = t_next = (self.k + 1) * T
        x[:] = self.plant._x
        fm[0] = F_m
        if self._coeffs is None:
            n = self.plant.n_sub
            times = self._times
            times[:n] = self.k * T + self.plant.substep_offsets
            times[n] = t_next
            phi, dphi, ddphi = self.config.trajectory.evaluate(times)
            motion[:n] = phi[:n]
            motion[n : 2 * n] = dphi[:n]
            motion[2 * n :] = (phi[n], dphi[n], ddphi[n])
        f.call()
        x1 = f.outputs[0]
        self.plant.set_state(x1[0], x1[1])
        self._row = f.outputs[1].tolist()
        self._check = float(f.outputs[2][0])
        self._deflection = float(f.outputs[3][0])

    def run(self, duration: float) -> FloatArray:
        """Rows for t = 0, T, ... < duration [s], as an (n, len(COLUMNS)) array."""
        n = round(duration / self.config.control_period)
        if not self._ready:
            self.setup(check_duration=max(duration, 1e-3))
        out = np.empty((n, len(COLUMNS)))
        for i in range(n):
            out[i] = self.make_step()
        return out
