"""Numeric CasADi Functions built from :mod:`exoassist.model.equations`.

These are the only way the rest of the code evaluates the paper's equations on
numbers: each Function is built once (SX) and cached.
"""

from __future__ import annotations

import threading
from functools import cache

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from . import equations as eq
from .compiled import FastFunction, compile_function
from .params import PARAM_NAMES, Parameters
from .trajectory import Trajectory, TrajectoryError

#: Names of the outputs of :func:`outputs_function`, in order.
OUTPUT_NAMES = ("F_s", "F_sr", "tau_req", "tau_e", "tau_h", "F_sd", "F_sn")


@cache
def outputs_function() -> ca.Function:
    """(phi, dphi, ddphi, y_m, dy_m, alpha, p_true, p_est) -> OUTPUT_NAMES, all scalars.

    F_s by Eq. (10), F_sr by Eq. (13) from p_est, tau_req = rhs of Eq. (5) with p_true,
    tau_e by Eq. (6), tau_h = tau_req - tau_e, F_sd by Eq. (17), F_sn by Eq. (16).
    """
    phi, dphi, ddphi, y, dy, alpha = (ca.SX.sym(n) for n in ("phi", "dphi", "ddphi", "y_m", "dy_m", "alpha"))
    pt = eq.SymbolicParameters.sym("p_true")
    pe = eq.SymbolicParameters.sym("p_est")
    F_s = eq.spring_force(pt, y, dy, phi, dphi)
    tau_req = eq.required_torque(pt, phi, dphi, ddphi)
    tau_e = eq.actuator_torque(pt, phi, F_s)
    outs = [
        F_s,
        eq.reference_force(pe, alpha, phi, dphi, ddphi),
        tau_req,
        tau_e,
        tau_req - tau_e,
        eq.disturbance_force(pt, phi, dphi),
        eq.nominal_force(pt, y, dy),
    ]
    return ca.Function(
        "outputs",
        [phi, dphi, ddphi, y, dy, alpha, pt.vec, pe.vec],
        outs,
        ["phi", "dphi", "ddphi", "y_m", "dy_m", "alpha", "p_true", "p_est"],
        list(OUTPUT_NAMES),
    )


@cache
def geometry_function() -> ca.Function:
    """(phi, p) -> (L_s [m], Delta L_s [m], cos psi, moment arm [m]) of Eqs. (6)-(8), (11)."""
    phi = ca.SX.sym("phi")
    p = eq.SymbolicParameters.sym("p")
    return ca.Function(
        "geometry",
        [phi, p.vec],
        [eq.actuator_length(p, phi), eq.length_change(p, phi), eq.cos_psi(p, phi), eq.moment_arm(p, phi)],
        ["phi", "p"],
        ["L_s", "dL_s", "cos_psi", "arm"],
    )


@cache
def reference_function() -> ca.Function:
    """(phi, dphi, ddphi, alpha, p_est) -> F_sr, Eq. (13); call ``.map(n)`` for vectors."""
    phi, dphi, ddphi, alpha = (ca.SX.sym(n) for n in ("phi", "dphi", "ddphi", "alpha"))
    pe = eq.SymbolicParameters.sym("p_est")
    return ca.Function(
        "reference",
        [phi, dphi, ddphi, alpha, pe.vec],
        [eq.reference_force(pe, alpha, phi, dphi, ddphi)],
        ["phi", "dphi", "ddphi", "alpha", "p_est"],
        ["F_sr"],
    )


#: Angles evaluated per call of the (compiled) mapped geometry Function.
_GEOMETRY_CHUNK = 4096
_geometry_lock = threading.Lock()


@cache
def _geometry_chunk() -> FastFunction:
    """geometry_function mapped over _GEOMETRY_CHUNK angles, compiled once (cached on disk)."""
    return compile_function(geometry_function().map("geometry_map", "serial", _GEOMETRY_CHUNK, [1], []))


def evaluate_geometry(phi: NDArray[np.float64], params: Parameters) -> dict[str, NDArray[np.float64]]:
    """Eqs. (6)-(8), (11) on an array of angles; returns arrays keyed like geometry_function."""
    phi = np.atleast_1d(np.asarray(phi, dtype=float)).ravel()
    n = phi.size
    out = {k: np.empty(n) for k in ("L_s", "dL_s", "cos_psi", "arm")}
    with _geometry_lock:
        f = _geometry_chunk()
        f.input("p")[:] = param_vector(params)
        angles = f.input("phi")
        for start in range(0, n, _GEOMETRY_CHUNK):
            part = phi[start : start + _GEOMETRY_CHUNK]
            angles[: part.size] = part
            angles[part.size :] = part[-1]
            if f.call() != 0:
                raise RuntimeError("geometry evaluation failed")
            for key in out:
                out[key][start : start + part.size] = f.output(key)[: part.size]
    return out


#: Smallest |moment arm| [m] (d_2 cos phi cos psi) a trajectory may reach.
MIN_MOMENT_ARM = 1e-3


def check_trajectory(traj: Trajectory, params: Parameters, duration: float, step: float = 1e-3) -> None:
    """Refuse a trajectory whose angle makes the paper's moment arm vanish within ``duration`` [s].

    Where d_2 cos(phi) cos(psi) -> 0, Eq. (13) would divide by zero; such a trajectory is
    refused with :class:`TrajectoryError` instead.  Sampled every ``step`` seconds.
    """
    n = max(2, int(np.ceil(duration / step)) + 1)
    t = np.linspace(0.0, duration, n)
    phi, dphi, ddphi = traj.evaluate(t)
    if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(dphi)) and np.all(np.isfinite(ddphi))):
        raise TrajectoryError(f"trajectory {traj.name!r} is not finite on [0, {duration:g}] s")
    geo = evaluate_geometry(phi, params)
    bad = np.flatnonzero(~np.isfinite(geo["arm"]) | (np.abs(geo["arm"]) < MIN_MOMENT_ARM) | (geo["L_s"] <= 0))
    if bad.size:
        i = int(bad[0])
        raise TrajectoryError(
            f"trajectory {traj.name!r} reaches phi = {phi[i]:.4f} rad at t = {t[i]:.3f} s, where the moment arm "
            f"d_2 cos(phi) cos(psi) = {geo['arm'][i]:.2e} m vanishes (|arm| must be >= {MIN_MOMENT_ARM:g} m); "
            "Eq. (13) is undefined there"
        )


def param_vector(params: Parameters) -> NDArray[np.float64]:
    """The parameters as the float vector CasADi Functions take (PARAM_NAMES order)."""
    return np.asarray([getattr(params, k) for k in PARAM_NAMES], dtype=float)
