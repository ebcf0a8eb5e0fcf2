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

from . import equations as eq
from .numeric import param_vector
from .params import Parameters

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
        self._p = param_vector(params)
        self._x = np.zeros(2)
        #: offsets of the sub-step end times within a period [s]
        self.substep_offsets = self.h * np.arange(1, self.n_sub + 1)

    def setup(self) -> None:
        """Build (or fetch from cache) the CasADi step Function."""
        self._f = plant_step_function(self.n_sub, self.h)

    def reset(self, phi0: float, dphi0: float) -> PlantState:
        """Start with the spring unloaded (F_s = 0): y_m = Delta L_s(phi0), y_m' = its rate."""
        p = self.params
        self._x = np.array([float(eq.length_change(p, phi0)), float(eq.length_change_rate(p, phi0, dphi0))])
        return self.state

    @property
    def state(self) -> PlantState:
        return PlantState(float(self._x[0]), float(self._x[1]))

    def make_step(self, F_m: float, phi_sub: np.ndarray, dphi_sub: np.ndarray) -> PlantState:
        """Advance one control period with F_m held; ``phi_sub``/``dphi_sub`` at sub-step ends."""
        if self._f is None:
            self.setup()
        assert self._f is not None
        self._x = np.asarray(self._f(self._x, F_m, phi_sub, dphi_sub, self._p)).ravel()
        return self.state
