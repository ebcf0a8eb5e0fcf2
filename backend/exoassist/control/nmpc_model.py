"""The NMPC's optimal control problem, built symbolically once per (n_p, rk4_steps, control period).

Prediction model: Eq. (12) with F_s of Eq. (10), both from :mod:`exoassist.model.equations`, the dry
friction F_cm sign(y_m') replaced by F_cm smooth_sign(y_m', eps); states x = (y_m [m], y_m' [m/s]),
input F_m [N] held over each control period T.  The prescribed arm motion enters the spring force
(the measured disturbance F_sd of Eq. 17) at every RK4 stage time t, t + h/2, t + h of every RK4
step (h = T / rk4_steps), not once per interval.

Multiple shooting over n_p intervals: decision vector W = [U_0, X_1, U_1, X_2, ..., U_{n_p-1}, X_{n_p}]
(scaled: U = F_m / SCALE_F, X = (y_m / SCALE_Y, y_m' / SCALE_V)), X_0 = the measured state,
continuity defects X_{i+1} - Phi(X_i, U_i) = 0 (Phi: one or more RK4 steps), cost Eq. (19)

    J / SCALE_F^2 = sum_{i=1}^{n_p} delta [(F_s(k+i) - F_sr(k+i)) / SCALE_F]^2
                  + sum_{i=0}^{n_p-1} lam [(F_m(k+i) - F_m(k+i-1)) / SCALE_F]^2,   F_m(k-1) = measured,

with F_sr(k+i) of Eq. (13) from the estimated parameters at the predicted motion, and the hard
bounds Eq. (20) F_m_min <= F_m <= F_m_max on every U_i.  (Only lam / delta shapes the optimum.)

The cost residuals are linear in W (F_s is affine in the states), so the Gauss-Newton Hessian is the
exact Hessian of the cost.  :func:`rti_function` is one Gauss-Newton SQP iteration: linearize the
defects at the current guess, solve the QP with CasADi's active-set ``qrqp`` (sparse, banded KKT),
take the full step; called once per sample it is the real-time iteration (RTI) scheme.
:func:`sqp_solver` is the same NLP for CasADi's ``sqpmethod`` (exact Hessian, qrqp), the reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ..model import equations as eq
from ..model.params import PARAM_NAMES

FloatArray = NDArray[np.float64]
#: A CasADi symbolic expression (SX or MX); the CasADi stubs are too narrow for expression code.
Sym = Any

#: Scales of the decision variables: force [N], position [m], velocity [m/s].
SCALE_F = 1000.0
SCALE_Y = 0.01
SCALE_V = 0.1
#: Iteration limit of the QP solver (an active-set change per iteration).
QP_MAX_ITER = 60

_I_FMIN = PARAM_NAMES.index("F_m_min")
_I_FMAX = PARAM_NAMES.index("F_m_max")


@dataclass(frozen=True)
class Layout:
    """Sizes and index helpers of the problem for n_p intervals of T [s], rk4_steps per interval."""

    n_p: int
    rk4_steps: int
    T: float

    @property
    def n_stage(self) -> int:
        """Number of stage times (t_k + j h/2, j = 0 .. 2 n_p rk4_steps)."""
        return 2 * self.n_p * self.rk4_steps + 1

    @property
    def n_w(self) -> int:
        return 3 * self.n_p

    def stage_offsets(self) -> FloatArray:
        """Stage times relative to t_k [s]; interval i ends at index 2 rk4_steps (i + 1)."""
        return np.arange(self.n_stage, dtype=float) * (self.T / (2 * self.rk4_steps))

    def end_index(self, i: int) -> int:
        """Stage index of the end of interval i (time t_k + (i + 1) T)."""
        return 2 * self.rk4_steps * (i + 1)

    def initial_guess(self, y_m: float, dy_m: float, F_m: float) -> FloatArray:
        """W with every state at (y_m, dy_m) and every input at F_m."""
        w = np.empty(self.n_w)
        w[0::3] = F_m / SCALE_F
        w[1::3] = y_m / SCALE_Y
        w[2::3] = dy_m / SCALE_V
        return w


INPUT_NAMES = ("x0", "u_prev", "phi", "dphi", "ddphi", "alpha", "p", "weights")


def _symbols(lay: Layout) -> dict[str, Sym]:
    n = lay.n_stage
    return {
        "x0": ca.SX.sym("x0", 2),
        "u_prev": ca.SX.sym("u_prev"),
        "phi": ca.SX.sym("phi", n),
        "dphi": ca.SX.sym("dphi", n),
        "ddphi": ca.SX.sym("ddphi", n),
        "alpha": ca.SX.sym("alpha"),
        "p": ca.SX.sym("p", len(PARAM_NAMES)),
        "weights": ca.SX.sym("weights", 3),  # delta, lam, eps
        "W": ca.SX.sym("W", lay.n_w),
    }


def continuous_dynamics(p: eq.ParamLike, x: Sym, F_m: Sym, F_sd: Sym, eps: Sym) -> Sym:
    """Prediction model x' = (y_m', y_m'') of Eq. (12) with smooth dry friction, states in SI units.

    The spring force is split as Eq. (15): F_s = F_sn(x) (Eq. 16) + F_sd (Eq. 17, the measured
    disturbance, given at the stage time).
    """
    F_s = eq.nominal_force(p, x[0], x[1]) + F_sd
    return ca.vertcat(x[1], eq.motor_acceleration(p, F_m, x[1], F_s, p.F_cm * eq.smooth_sign(x[1], eps)))


def _pieces(lay: Layout, s: dict[str, Sym]) -> tuple[Sym, Sym, Sym, Sym]:
    """(defects, cost residuals, predicted F_s, predicted F_sr) as SX of the symbols ``s``."""
    p = eq.SymbolicParameters(s["p"])
    W, phi, dphi, ddphi = s["W"], s["phi"], s["dphi"], s["ddphi"]
    delta, lam, eps = s["weights"][0], s["weights"][1], s["weights"][2]
    h = lay.T / lay.rk4_steps
    m = lay.rk4_steps

    # Eq. (17) at every stage time, once (the arm motion does not depend on the decision variables).
    F_sd = [eq.disturbance_force(p, phi[j], dphi[j]) for j in range(lay.n_stage)]

    def f(x: Sym, u: Sym, j: int) -> Sym:
        return continuous_dynamics(p, x, u, F_sd[j], eps)

    defects, resid, F_s_pred, F_sr_pred = [], [], [], []
    x = s["x0"]
    for i in range(lay.n_p):
        u = W[3 * i] * SCALE_F
        for j in range(m):
            a = 2 * (i * m + j)  # stage index of this RK4 step's start; a+1 its midpoint, a+2 its end
            k1 = f(x, u, a)
            k2 = f(x + h / 2 * k1, u, a + 1)
            k3 = f(x + h / 2 * k2, u, a + 1)
            k4 = f(x + h * k3, u, a + 2)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        Xi = W[3 * i + 1 : 3 * i + 3]
        defects.append(Xi - ca.vertcat(x[0] / SCALE_Y, x[1] / SCALE_V))
        x = ca.vertcat(Xi[0] * SCALE_Y, Xi[1] * SCALE_V)  # the next interval starts at the shooting node
        e = lay.end_index(i)
        F_s = eq.nominal_force(p, x[0], x[1]) + F_sd[e]
        F_sr = eq.reference_force(p, s["alpha"], phi[e], dphi[e], ddphi[e])
        u_before = s["u_prev"] / SCALE_F if i == 0 else W[3 * (i - 1)]
        resid.append(ca.sqrt(delta) * (F_s - F_sr) / SCALE_F)
        resid.append(ca.sqrt(lam) * (W[3 * i] - u_before))
        F_s_pred.append(F_s)
        F_sr_pred.append(F_sr)
    out = ca.cse([ca.vertcat(*defects), ca.vertcat(*resid), ca.vertcat(*F_s_pred), ca.vertcat(*F_sr_pred)])
    return out[0], out[1], out[2], out[3]


def _bounds(lay: Layout, p: Sym) -> tuple[Sym, Sym]:
    lo, hi = p[_I_FMIN] / SCALE_F, p[_I_FMAX] / SCALE_F
    inf = ca.inf
    lbx = ca.vertcat(*[v for _ in range(lay.n_p) for v in (lo, -inf, -inf)])
    ubx = ca.vertcat(*[v for _ in range(lay.n_p) for v in (hi, inf, inf)])
    return lbx, ubx


def _shift(v: Sym, block: int) -> Sym:
    """Drop the first block, repeat the last: the warm start of the next sample."""
    return ca.vertcat(v[block:], v[-block:])


@cache
def rti_function(n_p: int, rk4_steps: int, T: float) -> ca.Function:
    """One Gauss-Newton SQP iteration of the NMPC problem as one Function (code-generable).

    Inputs: x0 [y_m m, y_m' m/s], u_prev [N], phi/dphi/ddphi at the stage times, alpha, p (estimated
    parameters), weights [delta, lam, eps], W (guess), lam_x / lam_a (QP multiplier guesses).
    Outputs: F_m (first input, in bounds) [N], W_sol, W_shift, lam_x_sol, lam_a_sol, lam_x_shift,
    lam_a_shift, plan (the n_p inputs [N]), F_s_pred / F_sr_pred (at the interval ends [N]),
    cost (Eq. 19 of the QP solution [N^2]), viol (largest QP constraint violation, scaled).
    """
    lay = Layout(n_p, rk4_steps, T)
    s = _symbols(lay)
    defects, resid, F_s_pred, F_sr_pred = _pieces(lay, s)
    W = s["W"]
    Jr = ca.jacobian(resid, W)
    if ca.depends_on(Jr, W):
        raise AssertionError("cost residuals must be linear in W")
    r0 = ca.substitute(resid, W, ca.DM.zeros(lay.n_w))
    H = 2 * ca.mtimes(Jr.T, Jr)
    g = 2 * ca.mtimes(Jr.T, r0)
    A = ca.jacobian(defects, W)
    b = ca.mtimes(A, W) - defects
    ins = [s[k] for k in (*INPUT_NAMES, "W")]
    names = [*INPUT_NAMES, "W"]
    qp_data = ca.Function("nmpc_qp_data", ins, [H, g, A, b], names, ["H", "g", "A", "b"])
    post = ca.Function("nmpc_post", ins, [F_s_pred, F_sr_pred, ca.sumsqr(resid) * SCALE_F**2], names,
                       ["F_s_pred", "F_sr_pred", "cost"])
    qp = ca.conic("nmpc_qp", "qrqp", {"h": H.sparsity(), "a": A.sparsity()}, {
        "print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False,
        "max_iter": QP_MAX_ITER,
    })

    mx = [ca.MX.sym(n, v.sparsity()) for n, v in zip(names, ins, strict=True)]
    lam_x, lam_a = ca.MX.sym("lam_x", lay.n_w), ca.MX.sym("lam_a", 2 * n_p)
    Hm, gm, Am, bm = qp_data(*mx)
    lbx, ubx = _bounds(lay, mx[names.index("p")])
    sol = qp(h=Hm, g=gm, a=Am, lba=bm, uba=bm, lbx=lbx, ubx=ubx, x0=mx[-1], lam_x0=lam_x, lam_a0=lam_a)
    Ws = sol["x"]
    viol = ca.fmax(ca.norm_inf(ca.mtimes(Am, Ws) - bm), ca.fmax(ca.mmax(lbx - Ws), ca.mmax(Ws - ubx)))
    F_s_p, F_sr_p, cost = post(*mx[:-1], Ws)
    p_mx = mx[names.index("p")]
    plan = ca.fmin(ca.fmax(Ws[0::3] * SCALE_F, p_mx[_I_FMIN]), p_mx[_I_FMAX])
    outs = {
        "F_m": plan[0], "W_sol": Ws, "W_shift": _shift(Ws, 3), "lam_x_sol": sol["lam_x"], "lam_a_sol": sol["lam_a"],
        "lam_x_shift": _shift(sol["lam_x"], 3), "lam_a_shift": _shift(sol["lam_a"], 2), "plan": plan,
        "F_s_pred": F_s_p, "F_sr_pred": F_sr_p, "cost": cost, "viol": viol,
    }
    return ca.Function(f"nmpc_rti_{n_p}_{rk4_steps}", [*mx, lam_x, lam_a], list(outs.values()),
                       [*names, "lam_x", "lam_a"], list(outs.keys()))


@cache
def sqp_solver(n_p: int, rk4_steps: int, T: float, max_iter: int) -> tuple[ca.Function, ca.Function]:
    """CasADi ``sqpmethod`` + ``qrqp`` on the same NLP (the reference solver), and its bounds Function.

    The NLP parameter vector is the concatenation of :data:`INPUT_NAMES`; returns (solver,
    bounds(p) -> (lbx, ubx)).
    """
    lay = Layout(n_p, rk4_steps, T)
    s = _symbols(lay)
    defects, resid, _, _ = _pieces(lay, s)
    pvec = ca.vertcat(*(s[k] for k in INPUT_NAMES))
    nlp = {"x": s["W"], "p": pvec, "f": ca.sumsqr(resid), "g": defects}
    opts: dict[str, Any] = {
        "qpsol": "qrqp",
        "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
        "max_iter": max_iter, "print_header": False, "print_iteration": False, "print_status": False,
        "print_time": False, "error_on_fail": False,
    }
    solver = ca.nlpsol(f"nmpc_sqp_{n_p}_{rk4_steps}", "sqpmethod", nlp, opts)
    lbx, ubx = _bounds(lay, s["p"])
    return solver, ca.Function("nmpc_bounds", [s["p"]], [lbx, ubx])


@cache
def hold_function(n_stage: int) -> ca.Function:
    """(phi, dphi, ddphi at t_k, offsets) -> the motion at t_k + offsets with constant acceleration."""
    phi0, dphi0, ddphi0 = ca.SX.sym("phi0"), ca.SX.sym("dphi0"), ca.SX.sym("ddphi0")
    tau = ca.SX.sym("offsets", n_stage)
    return ca.Function(f"nmpc_hold_{n_stage}", [phi0, dphi0, ddphi0, tau],
                       [phi0 + tau * (dphi0 + 0.5 * ddphi0 * tau), dphi0 + ddphi0 * tau, ddphi0 * ca.DM.ones(n_stage)],
                       ["phi0", "dphi0", "ddphi0", "offsets"], ["phi", "dphi", "ddphi"])


def rk4_stability_margin(lay: Layout, M_m: float, K_s: float, B_s: float, B_m: float, F_cm: float,
                         eps: float) -> float:
    """|lambda| h of the stiffest linearization (at y_m' = 0, where smooth friction is steepest).

    RK4 is stable for |lambda h| below about 2.6 on this (damped) spectrum; the NMPC refuses more.
    """
    a = np.array([[0.0, 1.0], [-K_s / M_m, -(B_m + B_s + F_cm / eps) / M_m]])
    return float(np.max(np.abs(np.linalg.eigvals(a)))) * lay.T / lay.rk4_steps
