"""Solver faults: a wrapper that keeps the command safe when its controller fails.

:class:`FallbackController` wraps any controller (the NMPC in practice).  Each sample it asks the
inner controller for its command (``inner.solve(obs)`` when the controller has one, so failures
surface as exceptions instead of being absorbed, else ``inner.make_step(obs)``) and rejects the
answer when

* the call raised (``error``),
* the result is not a finite number (``nan``),
* the call took longer than the time budget (``timeout``; the late answer is discarded: a real-time
  loop would have had to act at the deadline.  The call itself is not interrupted, so the sample
  that overran still took its time).

A rejected answer is replaced by a safe command within [F_m_min, F_m_max]: first the **shifted
previous plan** (the inputs the inner controller planned at its last success for the samples after
it, if it exposes ``remaining_plan()``), and when that is used up a **saturated PID**
(``make_controller("pid")``, built lazily, reset when it takes over); if no PID is available, the
last command is held.  The inner controller is asked again every sample, so the loop returns to it
as soon as it answers well.  Every event is counted (:meth:`FallbackController.stats`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import ControlContext, Controller, ControllerConfig, ControllerError, Observation, clip, param

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: Modes of the last command (stats ``fallback_mode``).
MODE_INNER, MODE_PLAN, MODE_PID, MODE_HOLD = 0, 1, 2, 3


@dataclass(frozen=True)
class FallbackConfig(ControllerConfig):
    """Time budget of the inner controller, in control periods."""

    budget_periods: float = param(1.0, 0.001, 100.0, unit="control periods", tune=False,
                                  doc="longest acceptable inner step; a later answer is discarded")


class FallbackController(Controller):
    """``inner`` with a safe substitute command when it fails, returns NaN or overruns its budget."""

    name = ""  # a wrapper, not a registered controller
    Config = FallbackConfig

    def __init__(self, inner: Controller, config: ControllerConfig | None = None,
                 pid_config: Mapping[str, Any] | None = None) -> None:
        super().__init__(config)
        assert isinstance(self.config, FallbackConfig)
        self.inner = inner
        self.pid_config = dict(pid_config or {})
        self._pid: Controller | None = None
        self._pid_missing = False
        self.budget_s = 0.0
        self._plan: FloatArray = np.zeros(0)
        self._plan_i = 0
        self._zero_counters()

    @property
    def label(self) -> str:
        """For display: the inner controller's name and the wrapper."""
        return f"{self.inner.name}+fallback"

    def setup(self, ctx: ControlContext) -> None:
        super().setup(ctx)
        assert isinstance(self.config, FallbackConfig)
        self.budget_s = self.config.budget_periods * ctx.control_period
        self.inner.setup(ctx)
        if self._pid is not None:
            self._pid.setup(ctx)

    def reset(self) -> None:
        self.inner.reset()
        self._plan = np.zeros(0)
        self._plan_i = 0
        self._zero_counters()

    def prepare_preview(self, preview: object) -> None:
        """Pass the simulation's preview on to the inner controller (see Simulation.reset)."""
        prepare = getattr(self.inner, "prepare_preview", None)
        if prepare is not None:
            prepare(preview)

    def _zero_counters(self) -> None:
        self.n_errors = 0
        self.n_nans = 0
        self.n_timeouts = 0
        self.n_plan = 0
        self.n_pid = 0
        self.n_hold = 0
        self.mode = MODE_INNER
        self.last_reason = ""
        self._inner_last = 0.0
        self._inner_max = 0.0

    # -- one sample ----------------------------------------------------------------------------------
    def make_step(self, obs: Observation) -> float:
        assert self.ctx is not None, "setup() first"
        inner = self.inner
        call = getattr(inner, "solve", None) or inner.make_step
        t0 = time.perf_counter()
        reason = ""
        F_m: Any = None
        try:
            F_m = call(obs)
        except Exception as exc:  # any fault of the solver must leave the loop running
            reason = f"error: {type(exc).__name__}: {exc}"
            self.n_errors += 1
            if self.n_errors == 1:
                log.warning("%s failed, falling back: %s", inner.name, reason)
        dt = time.perf_counter() - t0
        self._inner_last = dt
        self._inner_max = max(self._inner_max, dt)
        if not reason:
            if isinstance(F_m, bool) or not isinstance(F_m, (int, float)) or not math.isfinite(F_m):
                reason = f"nan: {F_m!r}"
                self.n_nans += 1
            elif dt > self.budget_s:
                reason = f"timeout: {dt * 1e3:.3f} ms > {self.budget_s * 1e3:.3f} ms"
                self.n_timeouts += 1
        if not reason:
            self.mode = MODE_INNER
            self._take_plan()
            return clip(float(F_m), self.ctx)
        self.last_reason = reason
        return self._substitute(obs)

    def _take_plan(self) -> None:
        plan_fn = getattr(self.inner, "remaining_plan", None)
        plan = plan_fn() if plan_fn is not None else None
        self._plan = np.array(plan, dtype=float) if plan is not None else np.zeros(0)
        self._plan_i = 0

    def _substitute(self, obs: Observation) -> float:
        """The safe command: the shifted plan, then a saturated PID, else the last command held."""
        assert self.ctx is not None
        while self._plan_i < self._plan.size:
            u = float(self._plan[self._plan_i])
            self._plan_i += 1
            if math.isfinite(u):
                if self.mode != MODE_PLAN:
                    self.mode = MODE_PLAN
                self.n_plan += 1
                return clip(u, self.ctx)
        pid = self._get_pid()
        if pid is not None:
            if self.mode != MODE_PID:
                pid.reset()
                self.mode = MODE_PID
            try:
                u = float(pid.make_step(obs))
            except Exception as exc:  # pragma: no cover - the PID is plain arithmetic
                log.warning("fallback PID failed: %s", exc)
                u = math.nan
            if math.isfinite(u):
                self.n_pid += 1
                return clip(u, self.ctx)
        self.mode = MODE_HOLD
        self.n_hold += 1
        return clip(obs.F_m_prev if math.isfinite(obs.F_m_prev) else 0.0, self.ctx)

    def _get_pid(self) -> Controller | None:
        if self._pid is None and not self._pid_missing:
            from .base import make_controller

            try:
                pid = make_controller("pid", self.pid_config)
            except ControllerError as exc:
                log.warning("no PID to fall back on (%s); holding the last command instead", exc)
                self._pid_missing = True
                return None
            assert self.ctx is not None
            pid.setup(self.ctx)
            self._pid = pid
        return self._pid

    def stats(self) -> dict[str, float]:
        try:
            out = dict(self.inner.stats())
        except Exception:  # the inner controller's counters must not break ours
            out = {}
        out.update({
            "fallback_errors": float(self.n_errors),
            "fallback_nans": float(self.n_nans),
            "fallback_timeouts": float(self.n_timeouts),
            "fallback_events": float(self.n_errors + self.n_nans + self.n_timeouts),
            "fallback_plan_steps": float(self.n_plan),
            "fallback_pid_steps": float(self.n_pid),
            "fallback_hold_steps": float(self.n_hold),
            "fallback_mode": float(self.mode),
            "inner_ms_last": self._inner_last * 1e3,
            "inner_ms_max": self._inner_max * 1e3,
        })
        return out
