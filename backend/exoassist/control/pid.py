"""``pid``: a discrete PID on the force error e = F_sr - F_s, as the paper's comparison controller.

At sample k (period T = ctx.control_period):

    P_k = kp e_k
    I_k = I_{k-1} + ki T e_k                                   (backward-Euler integral)
    D_k = tau_d / (tau_d + T) D_{k-1} + kd / (tau_d + T) (e_k - e_{k-1})
          (backward-Euler discretisation of kd s / (tau_d s + 1): a first-order filtered derivative)
    F_m = sat(P_k + I_k + D_k)  in [F_m_min, F_m_max]

The derivative is zero on the first sample of a run (no kick from an unknown e_{-1}).
There is no feed-forward term (the paper's PID has none).

``anti_windup = False`` (default) is the paper's plain PID: the integral keeps integrating while
the output is saturated.  ``anti_windup = True`` is *conditional integration* (clamping): the
integral update of step k is skipped when the unsaturated output lies beyond a limit and e_k
would push it further beyond that limit; otherwise it integrates as usual.

Default gains (kp 20, ki 300 1/s, kd 0.05 s, tau_d 10 ms) come from a coarse grid on the shipped
plant (Traj.I and Traj.III, alpha 0.5, 5 ms, 6 s runs): they track (rms error ~0.4 N on Traj.I,
~1.5 N on Traj.III) without saturating.  Larger integral gains (ki >= 500 1/s at kp 20) make the
loop oscillate into saturation.  ``exoassist tune`` refines them by ISE.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .base import Controller, ControllerConfig, Observation, clip, param


@dataclass(frozen=True)
class PidConfig(ControllerConfig):
    """Gains of the force PID: F_m [N] from the force error e [N]."""

    kp: float = param(20.0, 0.0, 200.0, unit="N/N", doc="proportional gain")
    ki: float = param(300.0, 0.0, 1e4, unit="1/s", doc="integral gain (N of F_m per N s of error)")
    kd: float = param(0.05, 0.0, 1.0, unit="s", doc="derivative gain (N of F_m per N/s of error rate)")
    tau_d: float = param(0.01, 1e-4, 1.0, unit="s", doc="time constant of the derivative's first-order filter",
                         tune=False, log=True)
    anti_windup: bool = dataclasses.field(
        default=False, metadata={"tune": False, "doc": "conditional integration (clamping); off = the paper's plain PID"})


class PidController(Controller):
    """``pid``: PID on F_sr - F_s with a filtered derivative, saturated output, optional clamping anti-windup."""

    name = "pid"
    Config = PidConfig

    def __init__(self, config: ControllerConfig | None = None) -> None:
        super().__init__(config)
        self._integral = 0.0
        self._deriv = 0.0
        self._e_prev: float | None = None
        self._n_saturated = 0
        self._n_steps = 0
        self._n_clamped = 0

    def reset(self) -> None:
        self._integral = 0.0
        self._deriv = 0.0
        self._e_prev = None
        self._n_saturated = 0
        self._n_steps = 0
        self._n_clamped = 0

    def make_step(self, obs: Observation) -> float:
        assert self.ctx is not None, "setup() first"
        cfg: PidConfig = self.config  # type: ignore[assignment]
        T = self.ctx.control_period
        e = obs.F_sr - obs.F_s
        if self._e_prev is not None:
            a = cfg.tau_d / (cfg.tau_d + T)
            self._deriv = a * self._deriv + cfg.kd / (cfg.tau_d + T) * (e - self._e_prev)
        self._e_prev = e
        p_term = cfg.kp * e
        integral_new = self._integral + cfg.ki * T * e
        u = p_term + integral_new + self._deriv
        if cfg.anti_windup:
            if (u > self.ctx.F_m_max and e > 0.0) or (u < self.ctx.F_m_min and e < 0.0):
                integral_new = self._integral  # clamp: do not integrate further into saturation
                u = p_term + integral_new + self._deriv
                self._n_clamped += 1
        self._integral = integral_new
        F_m = clip(u, self.ctx)
        self._n_steps += 1
        if F_m != u:
            self._n_saturated += 1
        return F_m

    def stats(self) -> dict[str, float]:
        return {
            "steps": float(self._n_steps),
            "saturated_steps": float(self._n_saturated),
            "clamped_steps": float(self._n_clamped),
            "integral_N": float(self._integral),
        }
