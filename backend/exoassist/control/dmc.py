"""``dmc``: the paper's own formulation, Eqs. (18)-(23): a DMC re-linearised at every sample.

Model (built from :mod:`exoassist.model.equations`, never re-typed): the actuator plant of
Eq. (12) with the smooth dry-friction approximation F_cm tanh(y_m'/eps), and the output
F_s = F_sn + F_sd of Eqs. (15)-(17), with the measured disturbance F_sd as an input:

    x = (y_m, y_m'),   x' = f(x, F_m, F_sd),   F_s = h(x, F_sd).

At each sample k (period T) the controller

1. linearises f and h (CasADi jacobians) at the measured state x_k, the last command
   F_m(k-1) and the measured disturbance F_sd(k);
2. discretises the linearised model exactly (matrix exponential of an augmented matrix by
   scaling and squaring; zero-order hold on F_m, first-order hold on F_sd between samples,
   since the arm motion is smooth);
3. forms the dynamic matrix G|k (Eq. 18; n_p x n_u step-response coefficients g_i of F_s to
   a unit step of F_m), the disturbance dynamic matrix D|k (n_p x n_p responses of F_s to unit
   steps of F_sd) and the free response Y_u (F_m held at F_m(k-1), F_sd held at F_sd(k)), so
   that the prediction is Eq. (22)-(23):

       F_s_hat = G|k dF_m + F,   F = Y_u + D|k dY_d,   dY_d(i) = F_sd(k+i) - F_sd(k+i-1).

   Y_u includes the usual DMC output correction: the measured F_s(k) minus the model's
   F_s(k) (non-zero only under model mismatch), held over the horizon;
4. minimises Eq. (19), J = delta |F_s_hat - F_sr|^2 + lam |dF_m|^2 over dF_m in R^{n_u},
   subject to Eq. (20), F_m_min <= F_m(k-1) + sum_{j<=i} dF_m(j) <= F_m_max for every
   i < n_u, as a QP with a real solver (CasADi ``conic``, default qrqp), warm-started with
   the previous solution shifted by one sample.  The first move is applied.

Preview ``known``: the planned arm motion at t_k + i T (the preview's motion sampler when it has
one, else ``preview.sample``) gives F_sd(k+i) (Eq. 17) and F_sr(k+i) (Eq. 13 with the model's
estimated parameters and the measured alpha), the paper's known future reference.  ``hold``: the
future is unknown; the measured motion is extrapolated with constant acceleration,
phi(t_k + s) = phi + phi' s + phi'' s^2/2, and F_sd, F_sr follow from that extrapolation.

Limits (measured, see tests/test_dmc.py): the linearised friction is exact only while y_m' keeps
its sign over the horizon; the prediction of Eq. (22) matches the plant within 1 % of the force
swing in that case.  When the motor reverses, the re-linearisation at the next sample corrects it.

Speed: the model's parameters, T, eps and the weights are *inputs* of the symbolic functions,
so one build serves every parameter set; QP data and QP solve are one fused Function, code
generated and compiled once per structure (n_p, n_u, preview; cached on disk) and called through
ctypes on fixed buffers (:mod:`exoassist.model.compiled`); qrqp generates C, the other plugins are
evaluated by CasADi.  Every solution is checked by its KKT conditions (stationarity, feasibility,
complementarity and the multipliers' signs), solver-independently; a step that fails the check
holds the previous command (always feasible) and is counted in :meth:`DmcController.stats`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ..model import equations as eq
from ..model.compiled import FastFunction, compile_function
from ..model.numeric import param_vector
from ..model.params import Parameters
from .base import ControlContext, Controller, ControllerConfig, ControllerError, Observation, choice, clip, param

FloatArray = NDArray[np.float64]

#: QP solvers of CasADi's ``conic`` offered (all ship with the casadi wheel and run silently):
#: qrqp (CasADi's active-set), daqp (dual active-set), osqp (ADMM; tight tolerances).
QP_SOLVERS = ("qrqp", "daqp", "osqp")
#: Plugins whose C code CasADi can generate (the others are evaluated by CasADi).
CODEGEN_SOLVERS = frozenset({"qrqp"})
#: KKT tolerances of the solution check (relative; see :func:`kkt_residuals`).
KKT_TOL = 1e-6


@dataclass(frozen=True)
class DmcConfig(ControllerConfig):
    """Horizons and weights of Eq. (19); the model's friction smoothing."""

    n_p: int = param(20, 2, 100, unit="samples", doc="prediction horizon", tune=False, integer=True)
    n_u: int = param(5, 1, 20, unit="samples", doc="control horizon (moves optimised; then F_m is held); <= n_p",
                     integer=True)
    delta: float = param(1.0, 1e-6, 1e6, unit="1/N^2", doc="weight of the squared force error (Eq. 19)",
                         tune=False, log=True)
    lam: float = param(1e-5, 1e-9, 1e3, unit="1/N^2", doc="weight of the squared move dF_m (Eq. 19)", log=True)
    friction_eps: float = param(0.005, 1e-4, 1.0, unit="m/s",
                                doc="velocity scale of the model's smooth dry friction tanh(v/eps)",
                                tune=False, log=True)
    preview: str = choice("known", ("known", "hold"), doc="future F_sr and arm motion: planned, or extrapolated")
    qp_solver: str = choice("qrqp", QP_SOLVERS, doc="CasADi conic plugin solving the QP")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_u > self.n_p:
            raise ControllerError(f"n_u: must be <= n_p ({self.n_p}), got {self.n_u}")


# ----------------------------------------------------------------------------------------------
# The linearised, discretised model and the DMC matrices (symbolic, built once per structure)
# ----------------------------------------------------------------------------------------------

def _expm(M: Any, squarings: int, order: int = 10) -> Any:
    """exp(M) by Taylor series of M / 2^squarings, then squaring (symbolic; M small)."""
    n = M.shape[0]
    A = M / (2.0**squarings)
    term = ca.SX.eye(n)
    E = ca.SX.eye(n)
    for k in range(1, order + 1):
        term = ca.mtimes(term, A) / k
        E = E + term
    for _ in range(squarings):
        E = ca.mtimes(E, E)
    return E


def squarings_for(params: Parameters, T: float, eps: float) -> int:
    """Squarings s so that the 1-norm of A T / 2^s is <= 1/4 at every linearisation point.

    |A|_1 <= 1 + (K_s + B_m + B_s + F_cm / eps) / M_m (the friction slope is largest at y_m' = 0);
    with the Taylor order 10 of :func:`_expm` the truncation error is then below 1e-14.
    """
    p = params
    bound = T * (1.0 + (p.K_s + p.B_m + p.B_s + p.F_cm / eps) / p.M_m)
    return max(0, math.ceil(math.log2(max(bound, 1e-12) / 0.25)))


def _model(p: Any, eps: Any) -> tuple[Any, Any, Any, Any, Any]:
    """Symbols (x, u, d) and expressions f(x, u, d), h(x, d) from Eqs. (12), (15)-(17)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("F_m")
    d = ca.SX.sym("F_sd")
    y_m, dy_m = x[0], x[1]
    F_s = eq.nominal_force(p, y_m, dy_m) + d  # Eq. (15) with Eq. (16); d = F_sd, Eq. (17)
    friction = p.F_cm * eq.smooth_sign(dy_m, eps)
    f = ca.vertcat(dy_m, eq.motor_acceleration(p, u, dy_m, F_s, friction))
    return x, u, d, f, F_s


@dataclass(frozen=True)
class _Linearised:
    """The model linearised at (x, u, d) and discretised over T (symbolic in x, u, d, p, T, eps).

    One step of the deviation z = x - x_k: z+ = Phi z + Gu du + (Gd - Gs) dd_j + Gs dd_{j+1} + G1,
    with du = F_m - F_m(k-1), dd_j = F_sd(k+j) - F_sd(k); output F_s = h + C z + Dh dd.
    """

    x: Any
    u: Any
    d: Any
    h: Any
    Phi: Any
    Gu: Any
    Gd: Any
    Gs: Any
    G1: Any
    C: Any
    Dh: Any


def _linearise(ps: Any, T: Any, eps: Any, squarings: int) -> _Linearised:
    x, u, d, f, h = _model(ps, eps)
    A = ca.jacobian(f, x)
    B = ca.jacobian(f, u)
    E = ca.jacobian(f, d)
    # Augmented state w = [z (2); du; dd; slope; 1] with z = x - x_k, dd = F_sd - F_sd(k):
    # z' = A z + B du + E dd + f0, dd' = slope (first-order hold), the rest constant.
    M = ca.SX.zeros(6, 6)
    M[0:2, 0:2] = A
    M[0:2, 2] = B
    M[0:2, 3] = E
    M[0:2, 5] = f
    M[3, 4] = 1.0
    Phi_aug = _expm(M * T, squarings)
    return _Linearised(
        x, u, d, h, Phi=Phi_aug[0:2, 0:2], Gu=Phi_aug[0:2, 2], Gd=Phi_aug[0:2, 3],
        Gs=Phi_aug[0:2, 4] / T,  # multiplies (dd_{j+1} - dd_j)
        G1=Phi_aug[0:2, 5], C=ca.jacobian(h, x), Dh=ca.jacobian(h, d),  # Dh: F_sd's direct feed-through (= 1)
    )


def _step_responses(lin: _Linearised, n_p: int) -> tuple[list[Any], list[Any], list[Any]]:
    """g_i (to a unit step of F_m), q_i (to a unit step of F_sd) and the free drift C z_i, i = 1..n_p."""
    z_u = ca.SX.zeros(2, 1)
    z_d = ca.SX.zeros(2, 1)
    z_f = ca.SX.zeros(2, 1)
    g, q, free = [], [], []
    for i in range(1, n_p + 1):
        z_u = ca.mtimes(lin.Phi, z_u) + lin.Gu
        z_d = ca.mtimes(lin.Phi, z_d) + (lin.Gs if i == 1 else lin.Gd)  # dd_0 = 0, dd_j = 1 (j >= 1)
        z_f = ca.mtimes(lin.Phi, z_f) + lin.G1
        g.append(ca.mtimes(lin.C, z_u))
        q.append(ca.mtimes(lin.C, z_d) + lin.Dh)
        free.append(ca.mtimes(lin.C, z_f))
    return g, q, free


def _toeplitz(coef: list[Any], rows: int, cols: int) -> Any:
    """The lower-triangular Toeplitz matrix M[i, j] = coef[i - j] (i >= j) of Eq. (18)."""
    M = ca.SX.zeros(rows, cols)
    for i in range(rows):
        for j in range(min(i + 1, cols)):
            M[i, j] = coef[i - j]
    return M


@cache
def dmc_matrices_function(n_p: int, n_u: int, squarings: int) -> ca.Function:
    """The DMC quantities at one sample: (x, u_prev, F_sd, F_s_meas, p, T, eps) -> (G, D, Y_u, dY_d, F, F_s_model).

    Inputs: x = (y_m [m], y_m' [m/s]) measured, u_prev = F_m(k-1) [N], F_sd(k..k+n_p) [N] (n_p + 1),
    F_s_meas = measured F_s(k) [N], p the parameter vector (PARAM_NAMES order), T [s], eps [m/s].
    Outputs: G (n_p x n_u, Eq. 18), D (n_p x n_p), Y_u (n_p), dY_d (n_p), F = Y_u + D dY_d (Eq. 23),
    and the model's own F_s(k); the prediction of Eq. (22) is F_s_hat(k+1..k+n_p) = G dF_m + F.
    (The controller computes the same F by a recursion, without forming D; see :func:`qp_data_function`.)
    """
    ps = eq.SymbolicParameters.sym("p")
    T, eps = ca.SX.sym("T"), ca.SX.sym("eps")
    lin = _linearise(ps, T, eps, squarings)
    g, q, free = _step_responses(lin, n_p)
    G, Dm = _toeplitz(g, n_p, n_u), _toeplitz(q, n_p, n_p)
    d_all = ca.SX.sym("F_sd", n_p + 1)
    F_s_meas = ca.SX.sym("F_s_meas")
    x_k = ca.SX.sym("x", 2)
    u_prev = ca.SX.sym("u_prev")
    G, Dm, free_v, h_k = ca.substitute([G, Dm, ca.vertcat(*free), lin.h], [lin.x, lin.u, lin.d],
                                       [x_k, u_prev, d_all[0]])
    Y_u = F_s_meas + free_v  # = h_k + C z_free + (F_s_meas - h_k): the DMC output correction
    dY_d = d_all[1:] - d_all[:-1]
    F = Y_u + ca.mtimes(Dm, dY_d)
    return ca.Function(
        "dmc_matrices", [x_k, u_prev, d_all, F_s_meas, ps.vec, T, eps], [G, Dm, Y_u, dY_d, F, h_k],
        ["x", "u_prev", "F_sd", "F_s_meas", "p", "T", "eps"], ["G", "D", "Y_u", "dY_d", "F", "F_s_model"],
    )


def _free_and_disturbed(lin: _Linearised, d_all: Any, F_s_meas: Any, n_p: int) -> Any:
    """F = Y_u + D|k dY_d of Eq. (23), by running the discretised model (O(n_p), no D matrix)."""
    z = ca.SX.zeros(2, 1)
    dd = d_all - d_all[0]
    out = []
    for j in range(n_p):
        z = ca.mtimes(lin.Phi, z) + (lin.Gd - lin.Gs) * dd[j] + lin.Gs * dd[j + 1] + lin.G1
        out.append(F_s_meas + ca.mtimes(lin.C, z) + lin.Dh * dd[j + 1])
    return ca.vertcat(*out)


def build_dmc_matrices(params: Parameters, T: float, n_p: int, n_u: int, eps: float) -> ca.Function:
    """:func:`dmc_matrices_function` with the parameters, T and eps fixed: (x, u_prev, F_sd, F_s_meas) -> ..."""
    f = dmc_matrices_function(n_p, n_u, squarings_for(params, T, eps))
    x, u_prev, d, F_s = ca.MX.sym("x", 2), ca.MX.sym("u_prev"), ca.MX.sym("F_sd", n_p + 1), ca.MX.sym("F_s_meas")
    outs = f(x, u_prev, d, F_s, ca.DM(param_vector(params)), T, eps)
    return ca.Function("dmc_matrices_fixed", [x, u_prev, d, F_s], list(outs), ["x", "u_prev", "F_sd", "F_s_meas"],
                       f.name_out())


#: Inputs of the step, in order, besides the preview-specific motion (see :func:`qp_data_function`).
COMMON_INPUTS = ("x", "u_prev", "phi0", "dphi0", "ddphi0", "alpha", "F_s_meas", "p", "T", "eps", "weights")


@cache
def qp_data_function(n_p: int, n_u: int, squarings: int, preview: str) -> ca.Function:
    """Step inputs -> the QP data of Eqs. (19)-(20) and the prediction parts.

    Inputs: COMMON_INPUTS (weights = (delta, lam)), then for ``known`` the planned motion at
    t_k + i T, i = 1..n_p: phi, dphi, ddphi.  For ``hold`` the motion ahead is extrapolated from
    (phi0, dphi0, ddphi0) with constant acceleration.  F_sr(k+i) is Eq. (13) of that motion with
    the model's (estimated) parameters, F_sd(k+i) is Eq. (17).
    Outputs: H (n_u x n_u), g (n_u), lba, uba (n_u) of min 1/2 dU'H dU + g'dU, lba <= L dU <= uba;
    F (n_p), G (n_p x n_u), r = F_sr(k+1..k+n_p) (n_p).
    """
    ps = eq.SymbolicParameters.sym("p")
    x_k, u_prev, F_s_meas = ca.SX.sym("x", 2), ca.SX.sym("u_prev"), ca.SX.sym("F_s_meas")
    phi0, dphi0, ddphi0, alpha = (ca.SX.sym(n) for n in ("phi0", "dphi0", "ddphi0", "alpha"))
    T, eps, w = ca.SX.sym("T"), ca.SX.sym("eps"), ca.SX.sym("weights", 2)
    inputs = [x_k, u_prev, phi0, dphi0, ddphi0, alpha, F_s_meas, ps.vec, T, eps, w]
    names = list(COMMON_INPUTS)
    if preview == "known":
        phi, dphi, ddphi = ca.SX.sym("phi", n_p), ca.SX.sym("dphi", n_p), ca.SX.sym("ddphi", n_p)
        inputs += [phi, dphi, ddphi]
        names += ["phi", "dphi", "ddphi"]
    elif preview == "hold":
        s = T * ca.DM(np.arange(1, n_p + 1, dtype=float))
        phi = phi0 + dphi0 * s + 0.5 * ddphi0 * s**2
        dphi = dphi0 + ddphi0 * s
        ddphi = ca.repmat(ddphi0, n_p, 1)
    else:
        raise ControllerError(f"preview: must be one of known, hold, got {preview!r}")
    r = ca.vertcat(*[eq.reference_force(ps, alpha, phi[i], dphi[i], ddphi[i]) for i in range(n_p)])
    d_all = ca.vertcat(eq.disturbance_force(ps, phi0, dphi0),
                       *[eq.disturbance_force(ps, phi[i], dphi[i]) for i in range(n_p)])
    lin = _linearise(ps, T, eps, squarings)
    g, _, _ = _step_responses(lin, n_p)
    G = _toeplitz(g, n_p, n_u)
    F = _free_and_disturbed(lin, d_all, F_s_meas, n_p)
    G, F = ca.substitute([G, F], [lin.x, lin.u, lin.d], [x_k, u_prev, d_all[0]])
    delta, lam = w[0], w[1]
    H = 2.0 * (delta * ca.mtimes(G.T, G) + lam * ca.SX.eye(n_u))
    grad = 2.0 * delta * ca.mtimes(G.T, F - r)
    lba = ca.repmat(ps.F_m_min - u_prev, n_u, 1)
    uba = ca.repmat(ps.F_m_max - u_prev, n_u, 1)
    return ca.Function("dmc_qp_data", inputs, [H, grad, lba, uba, F, G, r], names,
                       ["H", "g", "lba", "uba", "F", "G", "r"])


def build_qp_solver(n_u: int, plugin: str) -> ca.Function:
    """The QP min 1/2 dU' H dU + g' dU s.t. lba <= L dU <= uba (L lower-triangular ones) as a CasADi conic."""
    H_sp = ca.Sparsity.dense(n_u, n_u)
    A_sp = ca.Sparsity.lower(n_u)
    opts: dict[str, Any] = {"error_on_fail": False}
    if plugin == "qrqp":
        opts.update(print_iter=False, print_header=False, print_info=False, max_iter=200)
    elif plugin == "osqp":
        opts.update(warm_start_primal=True, warm_start_dual=True,
                    osqp={"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": False, "max_iter": 20000})
    elif plugin not in QP_SOLVERS:
        raise ControllerError(f"qp_solver: must be one of {', '.join(QP_SOLVERS)}, got {plugin!r}")
    return ca.conic(f"dmc_qp_{plugin}", plugin, {"h": H_sp, "a": A_sp}, opts)


def kkt_residuals(H: Any, g: Any, A: Any, lba: Any, uba: Any, du: Any, lam: Any) -> Any:
    """(stationarity, infeasibility, complementarity) of a QP solution, each relative (dimensionless).

    Stationarity |H du + g + A' lam|_inf / (1 + |g|_inf + |H du|_inf); infeasibility: the largest
    bound violation of A du over (1 + |lba| + |uba|); complementarity: the largest
    max(lam, 0) (uba - A du) + max(-lam, 0) (A du - lba) over (1 + |g|_inf)(1 + |uba - lba|)
    (CasADi's sign convention: lam > 0 at an upper, < 0 at a lower bound).
    """
    Adu = ca.mtimes(A, du)
    Hdu = ca.mtimes(H, du)
    stat = ca.norm_inf(Hdu + g + ca.mtimes(A.T, lam)) / (1.0 + ca.norm_inf(g) + ca.norm_inf(Hdu))
    scale_b = 1.0 + ca.norm_inf(lba) + ca.norm_inf(uba)
    infeas = ca.mmax(ca.vertcat(ca.fmax(Adu - uba, 0.0), ca.fmax(lba - Adu, 0.0))) / scale_b
    comp_v = ca.fmax(lam, 0.0) * (uba - Adu) + ca.fmax(-lam, 0.0) * (Adu - lba)
    comp = ca.mmax(ca.fabs(comp_v)) / ((1.0 + ca.norm_inf(g)) * (1.0 + ca.norm_inf(uba - lba)))
    return ca.vertcat(stat, infeas, comp)


@cache
def step_function(n_p: int, n_u: int, squarings: int, preview: str, plugin: str) -> ca.Function:
    """The whole step as one Function: the QP data of :func:`qp_data_function`, solved, checked.

    Inputs: those of :func:`qp_data_function` plus the warm start du0, lam0 (n_u each).
    Outputs: du = dF_m(k..k+n_u-1) [N], lam_a (multipliers), pred = F_s_hat(k+1..k+n_p) of Eq. (22)
    [N], kkt = :func:`kkt_residuals` of the solution.
    """
    data = qp_data_function(n_p, n_u, squarings, preview)
    ins = [ca.MX.sym(data.name_in(i), data.sparsity_in(i)) for i in range(data.n_in())]
    du0, lam0 = ca.MX.sym("du0", n_u), ca.MX.sym("lam0", n_u)
    H, g, lba, uba, F, G, _ = data(*ins)
    A = ca.DM(np.tril(np.ones((n_u, n_u))))
    qp = build_qp_solver(n_u, plugin)
    sol = qp(h=H, g=g, a=A, lba=lba, uba=uba, x0=du0, lam_a0=lam0)
    du, lam = sol["x"], sol["lam_a"]
    outs = [du, lam, F + ca.mtimes(G, du), kkt_residuals(H, g, A, lba, uba, du, lam)]
    return ca.Function(f"dmc_step_{preview}_{plugin}_{n_p}_{n_u}_{squarings}", [*ins, du0, lam0], outs,
                       [*data.name_in(), "du0", "lam0"], ["du", "lam_a", "pred", "kkt"])


# ----------------------------------------------------------------------------------------------
# The controller
# ----------------------------------------------------------------------------------------------

class DmcController(Controller):
    """``dmc``: dynamic matrix control on the model re-linearised at every sample (Eqs. 18-23)."""

    name = "dmc"
    Config = DmcConfig

    def __init__(self, config: ControllerConfig | None = None) -> None:
        super().__init__(config)
        self._fast: FastFunction | None = None
        self._times: FloatArray = np.zeros(0)
        self._sampler: Any = None
        self._sampler_preview: Any = None
        self.reset()

    @property
    def cfg(self) -> DmcConfig:
        return self.config  # type: ignore[return-value]

    def setup(self, ctx: ControlContext) -> None:
        super().setup(ctx)
        cfg = self.cfg
        n_p, n_u = int(cfg.n_p), int(cfg.n_u)
        T = float(ctx.control_period)
        self._squarings = squarings_for(ctx.params_est, T, cfg.friction_eps)
        f = step_function(n_p, n_u, self._squarings, cfg.preview, cfg.qp_solver)
        self._fast = k = compile_function(f, compile=cfg.qp_solver in CODEGEN_SOLVERS)
        k.input("p")[:] = param_vector(ctx.params_est)
        k.input("T")[:] = T
        k.input("eps")[:] = cfg.friction_eps
        k.input("weights")[:] = (cfg.delta, cfg.lam)
        self._in = {name: k.input(name) for name in k.input_names}
        self._own_motion = tuple(self._in[n] for n in ("phi", "dphi", "ddphi")) if cfg.preview == "known" else ()
        self._out = {name: k.output(name) for name in k.output_names}
        self._times = T * np.arange(1, n_p + 1, dtype=float)
        self._sampler = None
        self._sampler_preview = None
        self.reset()

    @property
    def compiled(self) -> bool:
        """True when the step runs as compiled C (qrqp and a C compiler at hand)."""
        return self._fast is not None and self._fast.compiled

    def reset(self) -> None:
        n_u = int(self.cfg.n_u)
        self._du = np.zeros(n_u)
        self._lam = np.zeros(n_u)
        self._n_steps = 0
        self._n_fail = 0
        self._n_active = 0
        self._kkt_max = 0.0
        #: F_s_hat(k+1..k+n_p) of Eq. (22) for the last move chosen [N] (None after a failed step)
        self.last_prediction: FloatArray | None = None

    # -- inputs ----------------------------------------------------------------------------------
    def _load_motion(self, obs: Observation) -> None:
        """The planned motion at t_k + i T into the step's inputs (``known`` preview)."""
        assert self._fast is not None
        preview = obs.preview
        if preview is not self._sampler_preview:
            factory = getattr(preview, "motion_sampler", None)
            self._sampler = factory(self._times) if factory is not None else None
            self._sampler_preview = preview
            src = self._own_motion if self._sampler is None else (self._sampler.phi, self._sampler.dphi,
                                                                  self._sampler.ddphi)
            for name, arr in zip(("phi", "dphi", "ddphi"), src, strict=True):
                self._fast.bind_input(name, arr)
        if self._sampler is not None:
            self._sampler.sample(obs.t)
        else:
            phi, dphi, ddphi, _ = preview.sample(obs.t + self._times)
            for buf, v in zip(self._own_motion, (phi, dphi, ddphi), strict=True):
                buf[:] = v

    def _load_inputs(self, obs: Observation, u_prev: float) -> None:
        i = self._in
        i["x"][0], i["x"][1] = obs.y_m, obs.dy_m
        i["u_prev"][0] = u_prev
        i["phi0"][0], i["dphi0"][0], i["ddphi0"][0] = obs.phi, obs.dphi, obs.ddphi
        i["alpha"][0] = obs.alpha
        i["F_s_meas"][0] = obs.F_s
        # warm start: the previous moves and multipliers shifted by one sample
        i["du0"][:-1], i["du0"][-1] = self._du[1:], 0.0
        i["lam0"][:-1], i["lam0"][-1] = self._lam[1:], 0.0
        if self.cfg.preview == "known":
            self._load_motion(obs)

    def qp_matrices(self, obs: Observation) -> dict[str, FloatArray]:
        """The QP data (H, g, lba, uba, F, G, r) this controller would build for ``obs`` (for inspection)."""
        assert self.ctx is not None and self._fast is not None, "setup() first"
        self._load_inputs(obs, clip(float(obs.F_m_prev), self.ctx))
        data = qp_data_function(int(self.cfg.n_p), int(self.cfg.n_u), self._squarings, self.cfg.preview)
        args = [self._fast.inputs[self._fast.input_names.index(n)] for n in data.name_in()]
        res = data.call([ca.DM(a) for a in args])
        return {n: np.asarray(v) for n, v in zip(data.name_out(), res, strict=True)}

    # -- the step --------------------------------------------------------------------------------
    def make_step(self, obs: Observation) -> float:
        assert self.ctx is not None and self._fast is not None, "setup() first"
        n_u = int(self.cfg.n_u)
        u_prev = clip(float(obs.F_m_prev), self.ctx)
        self._load_inputs(obs, u_prev)
        status = self._fast.call()
        self._n_steps += 1
        out = self._out
        du, lam, kkt = out["du"], out["lam_a"], out["kkt"]
        ok = status == 0 and bool(np.all(np.isfinite(du)) and np.all(np.isfinite(lam)) and np.all(kkt <= KKT_TOL))
        if not ok:
            # Counted in stats(); hold the last command (always feasible); the next warm start is cold.
            self._n_fail += 1
            self._du = np.zeros(n_u)
            self._lam = np.zeros(n_u)
            self.last_prediction = None
            return u_prev
        self._kkt_max = max(self._kkt_max, float(np.max(kkt)))
        self._du = du.copy()
        self._lam = lam.copy()
        if np.any(lam != 0.0):
            self._n_active += 1
        self.last_prediction = out["pred"].copy()
        return clip(u_prev + float(du[0]), self.ctx)

    @property
    def planned_moves(self) -> FloatArray:
        """dF_m(k..k+n_u-1) [N] chosen at the last step."""
        return self._du.copy()

    def stats(self) -> dict[str, float]:
        return {
            "steps": float(self._n_steps),
            "qp_failures": float(self._n_fail),
            "steps_with_active_bounds": float(self._n_active),
            "max_kkt_residual": self._kkt_max,
            "compiled": float(self.compiled),
        }
