"""The paper's equations (5)-(17), written once.

Every function here takes CasADi symbols (SX or MX) *or* plain floats and returns
an expression built from them, so the same definitions feed the simulator, the
NMPC prediction model, the DMC linearization and the checks.  ``p`` is any object
with attribute access to the parameters (a :class:`Parameters` for numbers, a
:class:`SymbolicParameters` for symbols).

Units: angles in rad, lengths in m, forces in N, torques in N m, time in s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca

from .params import PARAM_NAMES

Expr = Any  # casadi.SX | casadi.MX | float


#: Anything with the parameters as attributes: a :class:`Parameters` (numbers) or a
#: :class:`SymbolicParameters` (CasADi symbols).  Kept as ``Any`` because the same code
#: serves floats and symbols.
ParamLike = Any


@dataclass(frozen=True)
class SymbolicParameters:
    """Parameters as entries of one CasADi vector ``vec`` in :data:`PARAM_NAMES` order."""

    vec: Any

    @classmethod
    def sym(cls, name: str = "p", kind: Any = ca.SX) -> SymbolicParameters:
        return cls(kind.sym(name, len(PARAM_NAMES)))

    def __getattr__(self, key: str) -> Expr:
        try:
            return self.vec[PARAM_NAMES.index(key)]
        except ValueError:
            raise AttributeError(key) from None


def required_torque(p: ParamLike, phi: Expr, dphi: Expr, ddphi: Expr) -> Expr:
    """Right-hand side of Eq. (5): I_p phi'' + B_p phi' + m_p g L_gp sin(phi) [N m]."""
    return p.I_p * ddphi + p.B_p * dphi + p.m_p * p.g * p.L_gp * ca.sin(phi)


def actuator_length(p: ParamLike, phi: Expr) -> Expr:
    """Eq. (8): L_s = sqrt(d_1^2 + d_2^2 - 2 d_1 d_2 cos(phi)) [m]."""
    return ca.sqrt(p.d_1**2 + p.d_2**2 - 2 * p.d_1 * p.d_2 * ca.cos(phi))


def cos_psi(p: ParamLike, phi: Expr) -> Expr:
    """Eq. (7): cos(psi) = (d_1^2 + L_s^2 - d_2^2) / (2 d_1 L_s)."""
    L_s = actuator_length(p, phi)
    return (p.d_1**2 + L_s**2 - p.d_2**2) / (2 * p.d_1 * L_s)


def moment_arm(p: ParamLike, phi: Expr) -> Expr:
    """The paper's moment arm d_2 cos(phi) cos(psi) of Eq. (6) [m]; F* of Eq. (9) is its inverse."""
    return p.d_2 * ca.cos(phi) * cos_psi(p, phi)


def actuator_torque(p: ParamLike, phi: Expr, F_s: Expr) -> Expr:
    """Eq. (6): tau_e = F_s d_2 cos(phi) cos(psi) [N m]."""
    return F_s * moment_arm(p, phi)


def length_change(p: ParamLike, phi: Expr) -> Expr:
    """Eq. (11): Delta L_s = L_s - sqrt(d_1^2 + d_2^2) [m]."""
    return actuator_length(p, phi) - ca.sqrt(p.d_1**2 + p.d_2**2)


def length_change_rate(p: ParamLike, phi: Expr, dphi: Expr) -> Expr:
    """Time derivative of Eq. (11): d(Delta L_s)/dt = d_1 d_2 sin(phi) phi' / L_s [m/s]."""
    return p.d_1 * p.d_2 * ca.sin(phi) * dphi / actuator_length(p, phi)


def spring_force(p: ParamLike, y_m: Expr, dy_m: Expr, phi: Expr, dphi: Expr) -> Expr:
    """Eq. (10): F_s = K_s (y_m - Delta L_s) + B_s (y_m' - Delta L_s') [N]."""
    return p.K_s * (y_m - length_change(p, phi)) + p.B_s * (dy_m - length_change_rate(p, phi, dphi))


def nominal_force(p: ParamLike, y_m: Expr, dy_m: Expr) -> Expr:
    """Eq. (16): F_sn = K_s y_m + B_s y_m' [N], the part driven by the motor."""
    return p.K_s * y_m + p.B_s * dy_m


def disturbance_force(p: ParamLike, phi: Expr, dphi: Expr) -> Expr:
    """Eq. (17): F_sd = -K_s Delta L_s - B_s Delta L_s' [N], the measured output disturbance."""
    return -p.K_s * length_change(p, phi) - p.B_s * length_change_rate(p, phi, dphi)


def reference_force(p_est: ParamLike, alpha: Expr, phi: Expr, dphi: Expr, ddphi: Expr) -> Expr:
    """Eq. (13): F_sr = alpha (I_p phi'' + B_p phi' + m_p g L_gp sin phi) / (d_2 cos phi cos psi) [N].

    Built from the *estimated* parameters ``p_est``.
    """
    return alpha * required_torque(p_est, phi, dphi, ddphi) / moment_arm(p_est, phi)


def human_torque(p: ParamLike, phi: Expr, dphi: Expr, ddphi: Expr, F_s: Expr) -> Expr:
    """Eq. (5) solved for tau_h with the actual SEA torque of Eq. (6) [N m]."""
    return required_torque(p, phi, dphi, ddphi) - actuator_torque(p, phi, F_s)


def motor_acceleration(p: ParamLike, F_m: Expr, dy_m: Expr, F_s: Expr, friction: Expr) -> Expr:
    """Eq. (12) solved for y_m'': (F_m - B_m y_m' - friction - F_s) / M_m [m/s^2].

    ``friction`` is the dry-friction force, F_cm sign(y_m') for the plant or a smooth
    approximation of it for a prediction model.
    """
    return (F_m - p.B_m * dy_m - friction - F_s) / p.M_m


def smooth_sign(v: Expr, eps: Expr) -> Expr:
    """A smooth approximation of sign(v): tanh(v / eps), for prediction models."""
    return ca.tanh(v / eps)
