"""``nmpc``: nonlinear MPC of the SEA force, multiple shooting, cost Eq. (19), bounds Eq. (20).

The problem (see :mod:`exoassist.control.nmpc_model`) is built once in :meth:`NmpcController.setup`
from the *estimated* parameters' model; every step it is warm-started with the previous solution
shifted by one interval.  Two solvers:

* ``rti`` (default): Gauss-Newton SQP, ``sqp_iter`` iterations per sample (1 = the real-time
  iteration), each one QP solved by CasADi's ``qrqp``; the whole iteration is one Function, code
  generated, compiled once (cached on disk) and called through ctypes on fixed buffers
  (:mod:`exoassist.model.compiled`).  The first sample after a reset runs extra iterations.
* ``sqpmethod``: CasADi's ``nlpsol('sqpmethod')`` with ``qrqp`` on the same NLP, called from Python
  (the plain-CasADi reference; slower).

Preview: ``known`` uses the planned motion, so F_sr(k+i) is the paper's known future reference;
``hold`` assumes the future unknown and extrapolates the measured phi, phi', phi'' with constant
acceleration, F_sr and F_sd then following from that extrapolated motion.  Either way the motion
enters the prediction at every RK4 stage time.

F_m is always within [F_m_min, F_m_max].  A failed solve (non-zero status, a non-finite result or a
QP that breaks its constraints) raises :class:`SolverError` from :meth:`NmpcController.solve`;
:meth:`NmpcController.make_step` then applies the shifted previous plan (or holds the last command)
and counts the failure; :mod:`exoassist.control.fallback` adds time budgets and a PID behind it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ..model.compiled import FastFunction, compile_function
from ..model.numeric import param_vector
from ..model.params import Parameters
from .base import ControlContext, Controller, ControllerConfig, ControllerError, Observation, choice, clip, param
from .nmpc_model import SCALE_F, Layout, hold_function, rk4_stability_margin, rti_function, sqp_solver

FloatArray = NDArray[np.float64]

#: Largest accepted QP constraint violation (scaled units) before a solve counts as failed.
VIOLATION_TOL = 1e-6
#: SQP iterations of the first sample after a reset (a cold start).
COLD_START_ITER = 8
#: Largest |lambda h| of RK4 accepted for the prediction model (RK4's real-axis limit is 2.785).
RK4_LIMIT = 2.5


def stable_eps(lay: Layout, pe: Parameters, eps: float) -> float:
    """``eps`` [m/s], raised if needed so that the RK4 prediction stays stable (|lambda h| <= RK4_LIMIT).

    The smooth friction F_cm tanh(v / eps) has slope F_cm / eps at v = 0, which makes the prediction
    model stiff for small eps; rather than refuse such settings, the smallest stable eps is used.
    """
    def margin(e: float) -> float:
        return rk4_stability_margin(lay, pe.M_m, pe.K_s, pe.B_s, pe.B_m, pe.F_cm, e)

    if margin(eps) <= RK4_LIMIT:
        return eps
    if margin(math.inf) > RK4_LIMIT:
        raise ControllerError(
            f"rk4_steps: {lay.rk4_steps} RK4 step(s) per {lay.T * 1e3:g} ms make the prediction of this actuator "
            f"unstable even without friction (|lambda h| = {margin(math.inf):.2f} > {RK4_LIMIT}); raise rk4_steps")
    lo, hi = eps, eps
    while margin(hi) > RK4_LIMIT:
        lo, hi = hi, hi * 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if margin(mid) > RK4_LIMIT else (lo, mid)
    return hi


class SolverError(RuntimeError):
    """The NMPC solve failed; the message says how."""


@dataclass(frozen=True)
class NmpcConfig(ControllerConfig):
    """Settings of the NMPC force controller (cost Eq. 19, bounds Eq. 20)."""

    n_p: int = param(20, 5, 80, integer=True, tune=False, doc="prediction horizon in control periods")
    delta: float = param(1.0, 1e-3, 1e3, log=True, doc="weight delta of the squared force error, Eq. (19)")
    lam: float = param(1e-6, 1e-10, 1.0, log=True, doc="weight lambda of the squared Delta F_m, Eq. (19)")
    eps: float = param(1e-3, 1e-4, 1.0, unit="m/s", log=True, tune=False,
                       doc="velocity scale of smooth_sign (tanh) for dry friction in the prediction model "
                           "(raised if needed to keep the RK4 prediction stable; see stats eps_used)")
    rk4_steps: int = param(2, 1, 8, integer=True, tune=False, doc="RK4 steps per control period in the prediction")
    sqp_iter: int = param(1, 1, 10, integer=True, tune=False, doc="SQP iterations per sample (1 = real-time iteration)")
    preview: str = choice("known", ("known", "hold"), doc="future motion known (planned) or held (extrapolated)")
    solver: str = choice("rti", ("rti", "sqpmethod"), doc="compiled Gauss-Newton RTI or CasADi sqpmethod")


class NmpcController(Controller):
    """``nmpc``: multiple-shooting NMPC of F_s with the measured disturbance F_sd predicted."""

    name = "nmpc"
    Config = NmpcConfig

    def __init__(self, config: ControllerConfig | None = None) -> None:
        super().__init__(config)
        cfg = self.config
        assert isinstance(cfg, NmpcConfig)
        self.cfg: NmpcConfig = cfg
        self.layout: Layout | None = None
        self._kernel: FastFunction | None = None
        self._hold: FastFunction | None = None
        self._sqp: tuple[ca.Function, ca.Function] | None = None
        self._preview_seen: object = None
        self._sampler: Any = None
        self._plan = np.zeros(int(cfg.n_p))
        self._plan_age = 0
        self._have_plan = False
        self._cold = True
        self._reset_counters()

    # -- lifecycle -----------------------------------------------------------------------------------
    def setup(self, ctx: ControlContext) -> None:
        super().setup(ctx)
        cfg = self.cfg
        lay = Layout(int(cfg.n_p), int(cfg.rk4_steps), float(ctx.control_period))
        pe = ctx.params_est
        self.eps_used = stable_eps(lay, pe, float(cfg.eps))
        self.layout = lay
        self._offsets = lay.stage_offsets()
        self._preview_seen = None  # new buffers below: bind the preview afresh
        self._sampler = None
        p = param_vector(pe)
        self._weights = np.array([cfg.delta, cfg.lam, self.eps_used])
        if cfg.solver == "rti":
            k = self._kernel = compile_function(rti_function(lay.n_p, lay.rk4_steps, lay.T))
            k.input("p")[:] = p
            k.input("weights")[:] = self._weights
            self._in_x0, self._in_u_prev, self._in_alpha = k.input("x0"), k.input("u_prev"), k.input("alpha")
            self._in_W, self._in_lx, self._in_la = k.input("W"), k.input("lam_x"), k.input("lam_a")
            self._out = {n: k.output(n) for n in k.output_names}
            self._own_motion = (k.input("phi"), k.input("dphi"), k.input("ddphi"))
        else:
            self._sqp = sqp_solver(lay.n_p, lay.rk4_steps, lay.T, int(cfg.sqp_iter))
            lbx, ubx = self._sqp[1](p)
            self._sqp_bounds = (np.asarray(lbx).ravel(), np.asarray(ubx).ravel())
            self._p_est = p
            n = lay.n_stage
            self._own_motion = (np.zeros(n), np.zeros(n), np.zeros(n))
            self._sqp_W = np.zeros(lay.n_w)
            self._sqp_lam_g = np.zeros(2 * lay.n_p)
        if cfg.preview == "hold":
            self._hold = compile_function(hold_function(lay.n_stage))
            self._hold.input("offsets")[:] = self._offsets
            self._hold_in = (self._hold.input("phi0"), self._hold.input("dphi0"), self._hold.input("ddphi0"))
        self._plan = np.zeros(lay.n_p)
        self.reset()

    def reset(self) -> None:
        self._cold = True
        self._have_plan = False
        self._plan_age = 0
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._n_steps = 0
        self._n_failures = 0
        self._n_saturated = 0
        self._t_last = 0.0
        self._t_max = 0.0
        self._t_sum = 0.0

    # -- one sample ----------------------------------------------------------------------------------
    def make_step(self, obs: Observation) -> float:
        """F_m [N] for the next period: the first input of the solved plan, or a safe substitute on failure."""
        try:
            return self.solve(obs)
        except SolverError:
            self._n_failures += 1
            return self.fallback_command(obs)

    def fallback_command(self, obs: Observation) -> float:
        """The shifted previous plan's input for this sample if one is left, else the last command (in bounds)."""
        assert self.ctx is not None
        plan = self.remaining_plan()
        if plan is not None and plan.size:
            self._plan_age += 1
            return clip(float(plan[0]), self.ctx)
        return clip(obs.F_m_prev if math.isfinite(obs.F_m_prev) else 0.0, self.ctx)

    def remaining_plan(self) -> FloatArray | None:
        """The last successful plan shifted to this sample: inputs [N] still ahead, or None."""
        if not self._have_plan:
            return None
        return self._plan[self._plan_age + 1 :].copy()

    def solve(self, obs: Observation) -> float:
        """Solve the NMPC problem for ``obs``; the first input [N]; raises SolverError on failure."""
        assert self.ctx is not None and self.layout is not None, "setup() first"
        t0 = time.perf_counter()
        try:
            self._fill_motion(obs)
            F_m = self._solve_rti(obs) if self._kernel is not None else self._solve_sqp(obs)
        except SolverError:
            self._cold = True  # the warm start may be garbage: start the next solve afresh
            raise
        dt = time.perf_counter() - t0
        self._n_steps += 1
        self._t_last = dt
        self._t_sum += dt
        if dt > self._t_max:
            self._t_max = dt
        if F_m <= self.ctx.F_m_min or F_m >= self.ctx.F_m_max:
            self._n_saturated += 1
        return F_m

    def _fill_motion(self, obs: Observation) -> None:
        """The arm motion at the stage times into the kernel's phi/dphi/ddphi inputs."""
        if self.cfg.preview == "hold":
            assert self._hold is not None
            a, b, c = self._hold_in
            a[0], b[0], c[0] = obs.phi, obs.dphi, obs.ddphi
            self._hold.call()
            if self._preview_seen is not self._hold:
                self._bind_motion(tuple(self._hold.outputs))
                self._preview_seen = self._hold
            return
        preview = obs.preview
        if preview is not self._preview_seen:
            self.prepare_preview(preview)
        if self._sampler is not None:
            self._sampler.sample(obs.t)
        else:
            phi, dphi, ddphi, _ = preview.sample(obs.t + self._offsets)
            own = self._own_motion
            own[0][:], own[1][:], own[2][:] = phi, dphi, ddphi

    def prepare_preview(self, preview: object) -> None:
        """Get ready for ``preview`` (build its fast sampler of the stage times) before the first step."""
        if self.cfg.preview == "hold" or self.layout is None:
            return
        self._preview_seen = preview
        factory = getattr(preview, "motion_sampler", None)
        self._sampler = factory(self._offsets) if factory is not None else None
        self._bind_motion(None if self._sampler is None else (self._sampler.phi, self._sampler.dphi,
                                                              self._sampler.ddphi))

    def _bind_motion(self, arrays: tuple[FloatArray, ...] | None) -> None:
        src = self._own_motion if arrays is None else arrays
        if self._kernel is not None:
            for name, arr in zip(("phi", "dphi", "ddphi"), src, strict=True):
                self._kernel.bind_input(name, arr)
        self._motion = src

    def _solve_rti(self, obs: Observation) -> float:
        k = self._kernel
        assert k is not None and self.layout is not None
        self._in_x0[0] = obs.y_m
        self._in_x0[1] = obs.dy_m
        self._in_u_prev[0] = obs.F_m_prev
        self._in_alpha[0] = obs.alpha
        out = self._out
        n_iter = int(self.cfg.sqp_iter)
        if self._cold:
            self._in_W[:] = self.layout.initial_guess(obs.y_m, obs.dy_m, obs.F_m_prev)
            self._in_lx[:] = 0.0
            self._in_la[:] = 0.0
            n_iter = max(n_iter, COLD_START_ITER)
        for i in range(n_iter):
            status = k.call()
            if status != 0:
                raise SolverError(f"NMPC kernel returned status {status}")
            if i < n_iter - 1:
                self._in_W[:] = out["W_sol"]
                self._in_lx[:] = out["lam_x_sol"]
                self._in_la[:] = out["lam_a_sol"]
        F_m = float(out["F_m"][0])
        viol = float(out["viol"][0])
        # (F_m is clipped with fmin/fmax, which map NaN to a bound: check the raw solution and the cost too)
        finite = math.isfinite(F_m) and math.isfinite(float(out["W_sol"][0])) and math.isfinite(float(out["cost"][0]))
        if not (finite and viol <= VIOLATION_TOL):
            raise SolverError(f"NMPC QP failed (F_m={F_m}, constraint violation {viol:.3g})")
        self._in_W[:] = out["W_shift"]
        self._in_lx[:] = out["lam_x_shift"]
        self._in_la[:] = out["lam_a_shift"]
        self._plan[:] = out["plan"]
        self._plan_age = 0
        self._have_plan = True
        self._cold = False
        return F_m

    def _solve_sqp(self, obs: Observation) -> float:
        assert self._sqp is not None and self.layout is not None and self.ctx is not None
        solver, _ = self._sqp
        lay = self.layout
        if self._cold:
            self._sqp_W = lay.initial_guess(obs.y_m, obs.dy_m, obs.F_m_prev)
            self._sqp_lam_g = np.zeros(2 * lay.n_p)
        phi, dphi, ddphi = self._motion
        pv = np.concatenate(([obs.y_m, obs.dy_m, obs.F_m_prev], phi, dphi, ddphi, [obs.alpha], self._p_est,
                             self._weights))
        try:
            sol = solver(x0=self._sqp_W, p=pv, lbx=self._sqp_bounds[0], ubx=self._sqp_bounds[1], lbg=0.0, ubg=0.0,
                         lam_g0=self._sqp_lam_g)
        except RuntimeError as exc:
            raise SolverError(f"sqpmethod failed: {exc}") from None
        w = np.asarray(sol["x"]).ravel()
        g = np.asarray(sol["g"]).ravel()
        if not (np.all(np.isfinite(w)) and np.max(np.abs(g)) <= 1e-4):
            raise SolverError(f"sqpmethod failed: {solver.stats().get('return_status')}")
        plan = np.clip(w[0::3] * SCALE_F, self.ctx.F_m_min, self.ctx.F_m_max)
        self._plan[:] = plan
        self._plan_age = 0
        self._have_plan = True
        lam_g = np.asarray(sol["lam_g"]).ravel()
        self._sqp_W = np.concatenate((w[3:], w[-3:]))
        self._sqp_lam_g = np.concatenate((lam_g[2:], lam_g[-2:]))
        self._cold = False
        return float(plan[0])

    # -- introspection -------------------------------------------------------------------------------
    def prediction(self) -> dict[str, FloatArray]:
        """The last RTI solution: plan [N], predicted F_s and F_sr [N] at the n_p interval ends."""
        if self._kernel is None:
            return {"plan": self._plan.copy()}
        return {k: self._out[k].copy() for k in ("plan", "F_s_pred", "F_sr_pred")}

    def stats(self) -> dict[str, float]:
        n = max(self._n_steps, 1)
        return {
            "solves": float(self._n_steps),
            "solver_failures": float(self._n_failures),
            "saturated_steps": float(self._n_saturated),
            "solve_ms_last": self._t_last * 1e3,
            "solve_ms_mean": self._t_sum / n * 1e3,
            "solve_ms_max": self._t_max * 1e3,
            "compiled": float(self._kernel is not None and self._kernel.compiled),
            "eps_used": float(getattr(self, "eps_used", self.cfg.eps)),
        }
