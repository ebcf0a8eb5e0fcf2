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

Preview ``known``: the future F_sr(k+i) and the arm motion (hence F_sd(k+i)) come from the
planned trajectory, as the paper's F_sr(k+i).  ``hold``: the future is unknown; the measured
motion is extrapolated with constant acceleration, phi(t_k + s) = phi + phi' s + phi'' s^2/2,
and F_sr(k+i) is Eq. (13) (estimated parameters) on that extrapolation.

Per step: one CasADi Function call builds the QP data, one ``conic`` call solves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ..model import equations as eq
from ..model.params import Parameters
from .base import ControlContext, Controller, ControllerConfig, ControllerError, Observation, choice, clip, param

FloatArray = NDArray[np.float64]

#: QP solvers of CasADi's ``conic`` offered (all ship with the casadi wheel and run silently):
#: qrqp (CasADi's active-set), daqp (dual active-set), osqp (ADMM; tight tolerances).
QP_SOLVERS = ("qrqp", "daqp", "osqp")


@dataclass(frozen=True)
class DmcConfig(ControllerConfig):
    """Horizons and weights of Eq. (19); the model's friction smoothing."""

    n_p: int = param(20, 2, 100, unit="samples", doc="prediction horizon", tune=False, integer=True)
    n_u: int = param(5, 1, 30, unit="samples", doc="control horizon (moves optimised; then F_m is held)",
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
# The linearised, discretised model and the DMC matrices (symbolic, built once per setup)
# ----------------------------------------------------------------------------------------------

def _expm(M: Any, squarings: int, order: int = 10) -> Any:
    """exp(M) by Taylor series of M / 2^squarings, then squaring (symbolic; M small and dense)."""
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


def _continuous_model(p: Any, eps: float) -> tuple[Any, Any, Any, Any, Any]:
    """Symbols (x, u, d) and expressions f(x, u, d), h(x, d) from Eqs. (12), (15)-(17)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("F_m")
    d = ca.SX.sym("F_sd")
    y_m, dy_m = x[0], x[1]
    F_s = eq.nominal_force(p, y_m, dy_m) + d  # Eq. (15) with Eq. (16); d = F_sd, Eq. (17)
    friction = p.F_cm * eq.smooth_sign(dy_m, eps)
    f = ca.vertcat(dy_m, eq.motor_acceleration(p, u, dy_m, F_s, friction))
    return x, u, d, f, F_s


def _squarings_for(params: Parameters, T: float, eps: float) -> int:
    """Squarings s so that the 1-norm of A T / 2^s is <= 1/4 at every linearisation point.

    |A|_1 <= 1 + (K_s + B_m + B_s + F_cm / eps) / M_m (the friction slope is largest at y_m' = 0).
    """
    p = params
    bound = T * (1.0 + (p.K_s + p.B_m + p.B_s + p.F_cm / eps) / p.M_m)
    return max(0, math.ceil(math.log2(max(bound, 1e-12) / 0.25)))


def build_dmc_matrices(params: Parameters, T: float, n_p: int, n_u: int, eps: float) -> ca.Function:
    """The DMC quantities at one sample, as a CasADi Function.

    Inputs: x [y_m m, y_m' m/s], u_prev [N] = F_m(k-1), d [n_p+1] = F_sd(k..k+n_p) [N],
    F_s_meas [N] = measured F_s(k).
    Outputs: G (n_p x n_u, Eq. 18), D (n_p x n_p), Y_u (n_p), dY_d (n_p), F = Y_u + D dY_d
    (n_p, Eq. 23) -- the prediction of Eq. (22) is F_s_hat(k+1..k+n_p) = G dF_m + F.
    """
    p = params
    x, u, d, f, h = _continuous_model(p, eps)
    A = ca.jacobian(f, x)
    B = ca.jacobian(f, u)
    E = ca.jacobian(f, d)
    C = ca.jacobian(h, x)
    Dh = ca.jacobian(h, d)  # direct feed-through of F_sd into F_s (= 1)
    # Augmented state w = [z (2); du; dd; slope; 1] with z = x - x_k, dd = F_sd - F_sd(k):
    # z' = A z + B du + E dd + f0, dd' = slope (first-order hold), the rest constant.
    M = ca.SX.zeros(6, 6)
    M[0:2, 0:2] = A
    M[0:2, 2] = B
    M[0:2, 3] = E
    M[0:2, 5] = f
    M[3, 4] = 1.0
    Phi_aug = _expm(M * T, _squarings_for(params, T, eps))
    Phi = Phi_aug[0:2, 0:2]
    Gu = Phi_aug[0:2, 2]
    Gd = Phi_aug[0:2, 3]
    Gs = Phi_aug[0:2, 4] / T  # times (dd_{j+1} - dd_j)
    G1 = Phi_aug[0:2, 5]
    # One step: z+ = Phi z + Gu du + (Gd - Gs) dd_j + Gs dd_{j+1} + G1

    # Step responses (z_0 = 0): to F_m (g_i), to F_sd (q_i), and the free drift.
    z_u = ca.SX.zeros(2, 1)
    z_d = ca.SX.zeros(2, 1)
    z_f = ca.SX.zeros(2, 1)
    g, q, free = [], [], []
    for i in range(1, n_p + 1):
        z_u = ca.mtimes(Phi, z_u) + Gu
        # unit step of F_sd at sample 1: dd_0 = 0, dd_j = 1 for j >= 1
        z_d = ca.mtimes(Phi, z_d) + (Gs if i == 1 else Gd)
        z_f = ca.mtimes(Phi, z_f) + G1
        g.append(ca.mtimes(C, z_u))
        q.append(ca.mtimes(C, z_d) + Dh)
        free.append(ca.mtimes(C, z_f))
    G = ca.SX.zeros(n_p, n_u)
    Dm = ca.SX.zeros(n_p, n_p)
    for i in range(n_p):
        for j in range(min(i + 1, n_u)):
            G[i, j] = g[i - j]
        for j in range(i + 1):
            Dm[i, j] = q[i - j]

    d_all = ca.SX.sym("d", n_p + 1)
    F_s_meas = ca.SX.sym("F_s_meas")
    x_k = ca.SX.sym("x_k", 2)
    u_prev = ca.SX.sym("u_prev")
    subs_from = [x, u, d]
    subs_to = [x_k, u_prev, d_all[0]]
    G, Dm, free_v = ca.substitute([G, Dm, ca.vertcat(*free)], subs_from, subs_to)
    h_k = ca.substitute(h, ca.vertcat(x, d), ca.vertcat(x_k, d_all[0]))
    Y_u = F_s_meas + free_v  # = h_k + correction + C z_free, correction = F_s_meas - h_k
    dY_d = d_all[1:] - d_all[:-1]
    F = Y_u + ca.mtimes(Dm, dY_d)
    return ca.Function(
        "dmc_matrices", [x_k, u_prev, d_all, F_s_meas], [G, Dm, Y_u, dY_d, F, h_k],
        ["x", "u_prev", "F_sd", "F_s_meas"], ["G", "D", "Y_u", "dY_d", "F", "F_s_model"],
    )


def build_qp_data(params: Parameters, T: float, cfg: DmcConfig) -> ca.Function:
    """Inputs of the step -> QP data (H, g, lba, uba) of Eq. (19)-(20) and the prediction parts.

    ``known``: (x, u_prev, phi0, dphi0, phi[n_p], dphi[n_p], F_sr[n_p], F_s_meas).
    ``hold``:  (x, u_prev, phi0, dphi0, ddphi0, alpha, F_s_meas); the future is extrapolated.
    Outputs: H (n_u x n_u), g (n_u), lba, uba (n_u), F (n_p), G (n_p x n_u), r (n_p) = F_sr ahead.
    """
    p = params
    n_p, n_u = int(cfg.n_p), int(cfg.n_u)
    mats = build_dmc_matrices(params, T, n_p, n_u, cfg.friction_eps)
    x_k = ca.SX.sym("x", 2)
    u_prev = ca.SX.sym("u_prev")
    F_s_meas = ca.SX.sym("F_s_meas")
    phi0, dphi0 = ca.SX.sym("phi0"), ca.SX.sym("dphi0")
    if cfg.preview == "known":
        phi = ca.SX.sym("phi", n_p)
        dphi = ca.SX.sym("dphi", n_p)
        r = ca.SX.sym("F_sr", n_p)
        inputs = [x_k, u_prev, phi0, dphi0, phi, dphi, r, F_s_meas]
        names = ["x", "u_prev", "phi0", "dphi0", "phi", "dphi", "F_sr", "F_s_meas"]
    else:
        ddphi0, alpha = ca.SX.sym("ddphi0"), ca.SX.sym("alpha")
        s = T * np.arange(1, n_p + 1)
        phi = phi0 + dphi0 * s + 0.5 * ddphi0 * s**2
        dphi = dphi0 + ddphi0 * s
        r = ca.vertcat(*[eq.reference_force(p, alpha, phi[i], dphi[i], ddphi0) for i in range(n_p)])
        inputs = [x_k, u_prev, phi0, dphi0, ddphi0, alpha, F_s_meas]
        names = ["x", "u_prev", "phi0", "dphi0", "ddphi0", "alpha", "F_s_meas"]
    d_all = ca.vertcat(eq.disturbance_force(p, phi0, dphi0),
                       *[eq.disturbance_force(p, phi[i], dphi[i]) for i in range(n_p)])
    G, _, _, _, F, _ = mats(x_k, u_prev, d_all, F_s_meas)
    dl, lam = float(cfg.delta), float(cfg.lam)
    H = 2.0 * (dl * ca.mtimes(G.T, G) + lam * ca.SX.eye(n_u))
    grad = 2.0 * dl * ca.mtimes(G.T, F - r)
    lba = ca.repmat(p.F_m_min - u_prev, n_u, 1)
    uba = ca.repmat(p.F_m_max - u_prev, n_u, 1)
    return ca.Function("dmc_qp_data", inputs, [H, grad, lba, uba, F, G, r], names,
                       ["H", "g", "lba", "uba", "F", "G", "r"])


def build_qp_solver(n_u: int, plugin: str) -> ca.Function:
    """The bound-constrained QP min 1/2 dU' H dU + g' dU s.t. lba <= L dU <= uba, L lower-triangular ones."""
    H_sp = ca.Sparsity.dense(n_u, n_u)
    A_sp = ca.Sparsity.lower(n_u)
    opts: dict[str, Any] = {"error_on_fail": False}
    if plugin == "qrqp":
        opts.update(print_iter=False, print_header=False, print_info=False)
    elif plugin == "osqp":
        opts.update(warm_start_primal=True, warm_start_dual=True,
                    osqp={"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8, "polish": False, "max_iter": 20000})
    return ca.conic("dmc_qp", plugin, {"h": H_sp, "a": A_sp}, opts)


def build_step_function(data: ca.Function, qp: ca.Function, n_u: int) -> ca.Function:
    """The whole step as one CasADi call: packed inputs -> packed (dF_m, lam_a, F_s_hat).

    Input: the inputs of ``data`` followed by the warm start (dF_m0 [n_u], lam_a0 [n_u]), all
    concatenated into one vector (one numpy->CasADi conversion per step).  Output: the QP's
    solution dF_m [n_u], its constraint multipliers [n_u] and the prediction of Eq. (22),
    F_s_hat = G dF_m + F [n_p], concatenated.
    """
    sizes = [data.numel_in(i) for i in range(data.n_in())] + [n_u, n_u]
    z = ca.MX.sym("z", sum(sizes))
    parts = ca.vertsplit(z, list(np.cumsum([0, *sizes])))
    ins = [ca.reshape(parts[i], data.size_in(i)) for i in range(data.n_in())]
    H, g, lba, uba, F, G, _ = data(*ins)
    A = ca.DM(np.tril(np.ones((n_u, n_u))))
    sol = qp(h=H, g=g, a=A, lba=lba, uba=uba, x0=parts[-2], lam_a0=parts[-1])
    out = ca.vertcat(sol["x"], sol["lam_a"], F + ca.mtimes(G, sol["x"]))
    return ca.Function("dmc_step", [z], [out], ["z"], ["out"])


class DmcController(Controller):
    """``dmc``: dynamic matrix control on the model re-linearised at every sample (Eqs. 18-23)."""

    name = "dmc"
    Config = DmcConfig

    def __init__(self, config: ControllerConfig | None = None) -> None:
        super().__init__(config)
        self._step: ca.Function | None = None
        self._times: FloatArray = np.zeros(0)
        self.reset()

    def setup(self, ctx: ControlContext) -> None:
        super().setup(ctx)
        cfg: DmcConfig = self.config  # type: ignore[assignment]
        n_u = int(cfg.n_u)
        self.qp_data = build_qp_data(ctx.params_est, ctx.control_period, cfg)
        self.qp_solver = build_qp_solver(n_u, cfg.qp_solver)
        self._step = build_step_function(self.qp_data, self.qp_solver, n_u)
        self._times = ctx.control_period * np.arange(1, int(cfg.n_p) + 1, dtype=float)
        self.reset()

    def reset(self) -> None:
        n_u = int(self.config.n_u)  # type: ignore[attr-defined]
        self._du = np.zeros(n_u)
        self._lam_a = np.zeros(n_u)
        self._n_steps = 0
        self._n_fail = 0
        self._n_active = 0
        #: F_s_hat(k+1..k+n_p) of Eq. (22) for the last move chosen [N]
        self.last_prediction: FloatArray | None = None

    def make_step(self, obs: Observation) -> float:
        assert self.ctx is not None and self._step is not None, "setup() first"
        cfg: DmcConfig = self.config  # type: ignore[assignment]
        n_u = int(cfg.n_u)
        u_prev = clip(float(obs.F_m_prev), self.ctx)
        head = [obs.y_m, obs.dy_m, u_prev, obs.phi, obs.dphi]
        if cfg.preview == "known":
            phi, dphi, _, F_sr = obs.preview.sample(obs.t + self._times)
            z = np.concatenate((head, phi, dphi, F_sr, (obs.F_s,), self._du[1:], (0.0,), self._lam_a[1:], (0.0,)))
        else:
            z = np.concatenate((head, (obs.ddphi, obs.alpha, obs.F_s), self._du[1:], (0.0,), self._lam_a[1:], (0.0,)))
        out = np.asarray(self._step(z)).ravel()
        self._n_steps += 1
        du, lam_a = out[:n_u], out[n_u : 2 * n_u]
        F_m = u_prev + np.cumsum(du)
        tol = 1e-6 * (self.ctx.F_m_max - self.ctx.F_m_min)
        ok = (bool(self._step.stats().get("success", False)) and bool(np.all(np.isfinite(out)))
              and bool(np.all(F_m >= self.ctx.F_m_min - tol)) and bool(np.all(F_m <= self.ctx.F_m_max + tol)))
        if not ok:
            # Counted in stats(); hold the last command (always feasible) and start the next warm start cold.
            self._n_fail += 1
            self._du = np.zeros(n_u)
            self._lam_a = np.zeros(n_u)
            self.last_prediction = None
            return u_prev
        self._du, self._lam_a = du, lam_a
        if np.any(np.abs(lam_a) > 0.0):
            self._n_active += 1
        self.last_prediction = out[2 * n_u :]
        return clip(float(F_m[0]), self.ctx)

    def stats(self) -> dict[str, float]:
        return {
            "steps": float(self._n_steps),
            "qp_failures": float(self._n_fail),
            "steps_with_active_bounds": float(self._n_active),
        }
