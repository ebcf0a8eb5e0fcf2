"""The actuator plant, Eq. (12) with dry friction, integrated at a fixed fine step.

Integration method (documented because sign(y_m') must neither chatter nor blow up):
each sub-step of length h is **backward (implicit) Euler with set-valued dry friction**
(Moreau's time-stepping).  Eq. (12) with Eq. (10) is affine in the new velocity v1:

    M_m (v1 - v0)/h + B_m v1 + F_s(y0 + h v1, v1, phi1, phi1') - F_m + F_cm s = 0,
    s in Sign(v1)

i.e. ``A v1 = b - F_cm s``.  A (> 0) and b are obtained symbolically from the same Eq. (10)
and (12) expressions by CasADi (jacobian and substitution), so no second copy of the dynamics
exists.  The unique solution is v1 = 0 when |b| <= F_cm (sticking: friction balances the
other forces exactly) and v1 = (b - F_cm sign(b)) / A otherwise (sliding); then y1 = y0 + h v1.
The scheme is unconditionally stable, has exact stiction and never chatters around v = 0.
The arm angle enters at each sub-step's end time, as the prescribed motion is known there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from . import equations as eq
from .compiled import FastFunction, compile_function
from .numeric import outputs_function, param_vector
from .params import Parameters
from .trajectory import HarmonicTrajectory, Trajectory

FloatArray = NDArray[np.float64]

#: The coarsest sub-step the plant may use [s] (the issue asks for <= 1 ms).
MAX_SUBSTEP = 1e-3
#: The default plant sub-step [s].
DEFAULT_SUBSTEP = 2.5e-4


def substeps_for(control_period: float, max_substep: float = DEFAULT_SUBSTEP) -> int:
    """Number of equal sub-steps per control period so that each is <= ``max_substep``."""
    if not math.isfinite(control_period) or control_period <= 0:
        raise ValueError(f"control period must be a positive number of seconds, got {control_period}")
    return max(1, math.ceil(control_period / min(max_substep, MAX_SUBSTEP) - 1e-9))


@cache
def plant_step_function(n_sub: int, h: float) -> ca.Function:
    """One control period: (x0=[y_m, dy_m], F_m, phi[n_sub], dphi[n_sub], p) -> x1.

    ``phi`` and ``dphi`` are the arm angle and rate at the end of each sub-step; F_m is
    held over the period (zero-order hold).
    """
    x0 = ca.SX.sym("x0", 2)
    F_m = ca.SX.sym("F_m")
    phi = ca.SX.sym("phi", n_sub)
    dphi = ca.SX.sym("dphi", n_sub)
    p = eq.SymbolicParameters.sym("p")

    # Residual of Eq. (12) without dry friction, in the unknown new velocity v1.
    y0, v0, v1, ph, dph = ca.SX.sym("y0"), ca.SX.sym("v0"), ca.SX.sym("v1"), ca.SX.sym("ph"), ca.SX.sym("dph")
    F_s1 = eq.spring_force(p, y0 + h * v1, v1, ph, dph)
    accel = eq.motor_acceleration(p, F_m, v1, F_s1, 0.0)  # friction handled below
    residual = p.M_m * ((v1 - v0) / h - accel)  # = M(v1-v0)/h + B v1 + F_s - F_m
    A = ca.jacobian(residual, v1)
    b = -ca.substitute(residual, v1, 0.0)
    step = ca.Function("substep", [y0, v0, ph, dph, F_m, p.vec], [ca.simplify(A), ca.simplify(b)])

    y, v = x0[0], x0[1]
    for j in range(n_sub):
        Aj, bj = step(y, v, phi[j], dphi[j], F_m, p.vec)
        slide = (bj - p.F_cm * ca.sign(bj)) / Aj
        v = ca.if_else(ca.fabs(bj) <= p.F_cm, 0.0, slide)
        y = y + h * v
    return ca.Function("plant_step", [x0, F_m, phi, dphi, p.vec], [ca.vertcat(y, v)], ["x0", "F_m", "phi", "dphi", "p"], ["x1"])


#: Most harmonics the compiled trajectory path evaluates itself (longer sums are sampled in numpy).
MAX_HARMONICS = 8
#: Length of a harmonic coefficient vector: offset, then MAX_HARMONICS amplitudes, rates, phases.
N_HARMONIC_COEFFS = 1 + 3 * MAX_HARMONICS


def harmonic_count(traj: Trajectory) -> int | None:
    """Number of harmonics of a trajectory the compiled path can evaluate, else None."""
    if not isinstance(traj, HarmonicTrajectory) or len(traj.harmonics) > MAX_HARMONICS:
        return None
    return len(traj.harmonics)


def harmonic_coefficients(traj: Trajectory) -> FloatArray | None:
    """[offset, A_1..A_8, omega_1..omega_8, phase_1..phase_8] of a harmonic trajectory (zero-padded), else None."""
    if not isinstance(traj, HarmonicTrajectory) or len(traj.harmonics) > MAX_HARMONICS:
        return None
    c = np.zeros(N_HARMONIC_COEFFS)
    c[0] = traj.offset
    for i, hm in enumerate(traj.harmonics):
        c[1 + i], c[1 + MAX_HARMONICS + i], c[1 + 2 * MAX_HARMONICS + i] = hm.amplitude, hm.omega, hm.phase
    return c


def harmonic_motion(t: ca.SX, coeffs: ca.SX, n_harm: int = MAX_HARMONICS) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(phi [rad], phi' [rad/s], phi'' [rad/s^2]) of ``offset + sum A sin(omega t + phase)`` at time ``t`` [s].

    The CasADi form of :meth:`HarmonicTrajectory.evaluate` (same terms, same order), so the compiled
    step can evaluate the prescribed motion itself; ``coeffs`` as :func:`harmonic_coefficients`, of
    which the first ``n_harm`` harmonics are used.
    """
    phi, dphi, ddphi = coeffs[0], ca.SX(0.0), ca.SX(0.0)
    for i in range(n_harm):
        a, w, ph = coeffs[1 + i], coeffs[1 + MAX_HARMONICS + i], coeffs[1 + 2 * MAX_HARMONICS + i]
        arg = w * t + ph
        s, c = ca.sin(arg), ca.cos(arg)
        phi = phi + a * s
        dphi = dphi + a * w * c
        ddphi = ddphi - a * w**2 * s
    return phi, dphi, ddphi


def _row(t: ca.SX, phi: ca.SX, dphi: ca.SX, ddphi: ca.SX, x: ca.SX, alpha: ca.SX, pt: ca.SX,
         pe: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The sample row of :data:`exoassist.sim.columns.COLUMNS` at ``t`` with F_m left 0 (set by the caller),
    and the spring deflection y_m - Delta L_s [m] (Eq. 10's elastic term over K_s)."""
    F_s, F_sr, tau_req, tau_e, tau_h, _, _ = outputs_function()(phi, dphi, ddphi, x[0], x[1], alpha, pt, pe)
    row = ca.vertcat(t, phi, dphi, ddphi, x[0], x[1], 0.0, F_s, F_sr, F_sr - F_s, tau_req, tau_e, tau_h)
    return row, x[0] - eq.length_change(eq.SymbolicParameters(pt), phi)


@cache
def period_function(n_sub: int, h: float, n_harm: int | None) -> ca.Function:
    """The closed loop's plant side of one control period as one Function (one compiled call per period).

    (t, t_next, x, F_m, alpha, p_true, p_est, motion) -> (x_next, row_next, check, deflection): the plant
    of :func:`plant_step_function` from t to t_next with F_m held, then the measured row at t_next
    (F_m entry 0), ``check`` = the sum of x_next and the row (non-finite iff any of them is) and the
    spring deflection y_m - Delta L_s [m] at t_next.
    ``motion`` is the harmonic coefficient vector (``n_harm`` harmonics used) or, for ``n_harm`` None,
    [phi(n_sub), phi'(n_sub)] at the sub-step ends followed by [phi, phi', phi''] at t_next.
    """
    t, t_next, F_m, alpha = ca.SX.sym("t"), ca.SX.sym("t_next"), ca.SX.sym("F_m"), ca.SX.sym("alpha")
    x = ca.SX.sym("x", 2)
    pt, pe = ca.SX.sym("p_true", 14), ca.SX.sym("p_est", 14)
    if n_harm is not None:
        motion = ca.SX.sym("motion", N_HARMONIC_COEFFS)
        sub = [harmonic_motion(t + h * (j + 1), motion, n_harm) for j in range(n_sub)]
        phi_sub = ca.vertcat(*(s[0] for s in sub))
        dphi_sub = ca.vertcat(*(s[1] for s in sub))
        phi1, dphi1, ddphi1 = harmonic_motion(t_next, motion, n_harm)
    else:
        motion = ca.SX.sym("motion", 2 * n_sub + 3)
        phi_sub, dphi_sub = motion[:n_sub], motion[n_sub : 2 * n_sub]
        phi1, dphi1, ddphi1 = motion[2 * n_sub], motion[2 * n_sub + 1], motion[2 * n_sub + 2]
    x1 = plant_step_function(n_sub, h)(x, F_m, phi_sub, dphi_sub, pt)
    row, deflection = _row(t_next, phi1, dphi1, ddphi1, x1, alpha, pt, pe)
    check = ca.sum1(row) + ca.sum1(x1)
    return ca.Function(f"period_{'s' if n_harm is None else f'h{n_harm}_'}{n_sub}", [t, t_next, x, F_m, alpha, pt, pe, motion],
                       [x1, row, check, deflection], ["t", "t_next", "x", "F_m", "alpha", "p_true", "p_est", "motion"],
                       ["x_next", "row", "check", "deflection"])


@cache
def measure_function(n_harm: int | None) -> ca.Function:
    """(t, x, alpha, p_true, p_est, motion) -> (row, check, deflection): the measured row at ``t`` (F_m entry 0),
    its sum (non-finite iff any entry is) and the spring deflection y_m - Delta L_s [m].

    ``motion`` is the harmonic coefficient vector (``n_harm`` used) or, for None, [phi, phi', phi''] at ``t``.
    """
    t, alpha = ca.SX.sym("t"), ca.SX.sym("alpha")
    x = ca.SX.sym("x", 2)
    pt, pe = ca.SX.sym("p_true", 14), ca.SX.sym("p_est", 14)
    motion = ca.SX.sym("motion", 3 if n_harm is None else N_HARMONIC_COEFFS)
    phi, dphi, ddphi = (motion[0], motion[1], motion[2]) if n_harm is None else harmonic_motion(t, motion, n_harm)
    row, deflection = _row(t, phi, dphi, ddphi, x, alpha, pt, pe)
    return ca.Function(f"measure_{'s' if n_harm is None else f'h{n_harm}'}", [t, x, alpha, pt, pe, motion],
                       [row, ca.sum1(row), deflection], ["t", "x", "alpha", "p_true", "p_est", "motion"],
                       ["row", "check", "deflection"])


@cache
def motion_function(n: int, n_harm: int = MAX_HARMONICS) -> ca.Function:
    """(t0, offsets[n], coeffs) -> (phi, phi', phi'') of a harmonic trajectory at t0 + offsets (n each).

    One point's evaluation mapped over the n times (a loop in the generated code, so it compiles fast).
    """
    t, c = ca.SX.sym("t"), ca.SX.sym("coeffs", N_HARMONIC_COEFFS)
    point = ca.Function("motion_point", [t, c], list(harmonic_motion(t, c, n_harm)))
    t0, offsets, coeffs = ca.MX.sym("t0"), ca.MX.sym("offsets", n), ca.MX.sym("coeffs", N_HARMONIC_COEFFS)
    phi, dphi, ddphi = point.map(n, "serial")((t0 + offsets).T, coeffs)
    return ca.Function(f"motion_{n}_h{n_harm}", [t0, offsets, coeffs], [phi.T, dphi.T, ddphi.T],
                       ["t0", "offsets", "coeffs"], ["phi", "dphi", "ddphi"])


@dataclass
class PlantState:
    """Motor nut position y_m [m] and velocity dy_m [m/s]."""

    y_m: float
    dy_m: float


class SeaPlant:
    """The FUM-LSEA actuator driven by a motor force F_m [N], with the prescribed arm motion.

    Lifecycle, like every component: configure (constructor), :meth:`setup`, :meth:`reset`,
    then :meth:`make_step` once per control period.
    """

    def __init__(self, params: Parameters, control_period: float, max_substep: float = DEFAULT_SUBSTEP) -> None:
        self.params = params
        self.control_period = float(control_period)
        self.n_sub = substeps_for(self.control_period, max_substep)
        self.h = self.control_period / self.n_sub
        self._f: ca.Function | None = None
        self._fast: FastFunction | None = None
        self._p = param_vector(params)
        self._x = np.zeros(2)
        #: offsets of the sub-step end times within a period [s]
        self.substep_offsets = self.h * np.arange(1, self.n_sub + 1)

    def setup(self) -> None:
        """Build (or fetch from cache) the CasADi step Function and its compiled form."""
        self._f = plant_step_function(self.n_sub, self.h)
        self._fast = compile_function(self._f)
        self._fast.input("p")[:] = self._p

    def reset(self, phi0: float, dphi0: float) -> PlantState:
        """Start with the spring unloaded (F_s = 0): y_m = Delta L_s(phi0), y_m' = its rate."""
        p = self.params
        self._x = np.array([float(eq.length_change(p, phi0)), float(eq.length_change_rate(p, phi0, dphi0))])
        return self.state

    @property
    def state(self) -> PlantState:
        return PlantState(float(self._x[0]), float(self._x[1]))

    def set_state(self, y_m: float, dy_m: float) -> None:
        """Overwrite the state (the closed loop's fused step advances the plant itself)."""
        self._x[0] = y_m
        self._x[1] = dy_m

    def make_step(self, F_m: float, phi_sub: np.ndarray, dphi_sub: np.ndarray) -> PlantState:
        """Advance one control period with F_m held; ``phi_sub``/``dphi_sub`` at sub-step ends."""
        if self._fast is None:
            self.setup()
        f = self._fast
        assert f is not None
        x_in, fm_in, phi_in, dphi_in, _ = f.inputs
        x_in[:] = self._x
        fm_in[0] = F_m
        phi_in[:] = phi_sub
        dphi_in[:] = dphi_sub
        if f.call() != 0:
            raise RuntimeError("plant step failed")
        self._x = f.outputs[0].copy()
        return self.state
