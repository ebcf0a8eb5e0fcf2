"""Solver faults: the fallback wrapper with injected failures (raise, NaN, overrun) of a real NMPC."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest

from exoassist.control.base import ControlContext, Observation, make_controller
from exoassist.control.fallback import MODE_INNER, MODE_PID, MODE_PLAN, FallbackConfig, FallbackController
from exoassist.control.nmpc import NmpcController, SolverError
from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_III
from exoassist.sim.columns import INDEX
from exoassist.sim.simulation import Simulation, SimulationConfig

P = default_parameters()
T = 0.005
FAIL_FROM = 60  # first failing sample


class Faulty(NmpcController):
    """A real NMPC whose solve fails in a chosen way on samples [FAIL_FROM, fail_to)."""

    name = ""  # not registered
    mode = "raise"
    fail_to = FAIL_FROM + 5

    def solve(self, obs: Observation) -> float:
        if FAIL_FROM <= obs.k < self.fail_to:
            if self.mode == "raise":
                raise SolverError("injected failure")
            if self.mode == "nan":
                super().solve(obs)
                return math.nan
            if self.mode == "sleep":
                time.sleep(0.05)  # 10 control periods
            if self.mode == "crash":
                raise ZeroDivisionError("injected bug")
        return super().solve(obs)


def faulty(mode: str, fail_to: int) -> Faulty:
    c = Faulty()
    c.mode = mode
    c.fail_to = fail_to
    return c


def closed_loop(inner: Any, n: int, budget_periods: float = 100.0) -> tuple[np.ndarray, FallbackController, list]:
    fb = FallbackController(inner, FallbackConfig(budget_periods=budget_periods))
    sim = Simulation(SimulationConfig(P, traj_III(), alpha=0.5), fb)
    sim.setup(check_duration=n * T)
    rows, modes = [], []
    plans: dict[int, np.ndarray | None] = {}
    for k in range(n):
        if k == FAIL_FROM:
            plans[k] = inner.remaining_plan()
        rows.append(sim.make_step())
        modes.append(fb.mode)
    return np.array(rows), fb, [plans.get(FAIL_FROM), modes]


@pytest.mark.parametrize("mode,stat", [("raise", "fallback_errors"), ("nan", "fallback_nans"),
                                       ("crash", "fallback_errors")])
def test_short_failure_uses_the_shifted_plan(mode: str, stat: str) -> None:
    rows, fb, (plan, modes) = closed_loop(faulty(mode, FAIL_FROM + 5), 200)
    assert plan is not None
    np.testing.assert_array_equal(rows[FAIL_FROM : FAIL_FROM + 5, INDEX["F_m"]], np.clip(plan[:5], -1500, 1500))
    s = fb.stats()
    assert s[stat] == 5 and s["fallback_events"] == 5
    assert s["fallback_plan_steps"] == 5 and s["fallback_pid_steps"] == 0
    assert modes[FAIL_FROM] == MODE_PLAN and modes[FAIL_FROM + 5] == MODE_INNER
    assert np.all(np.isfinite(rows)) and np.all(np.abs(rows[:, INDEX["F_m"]]) <= P.F_m_max)


def test_overrun_is_discarded_and_counted() -> None:
    # budget 2 periods = 10 ms, the injected overrun 50 ms (a loaded machine may add a spurious timeout)
    rows, fb, (plan, modes) = closed_loop(faulty("sleep", FAIL_FROM + 3), 120, budget_periods=2.0)
    assert plan is not None
    s = fb.stats()
    assert s["fallback_timeouts"] >= 3 and s["fallback_errors"] == 0
    assert modes[FAIL_FROM : FAIL_FROM + 3] == [MODE_PLAN] * 3
    np.testing.assert_array_equal(rows[FAIL_FROM : FAIL_FROM + 3, INDEX["F_m"]], plan[:3])
    assert s["inner_ms_max"] >= 50.0


def test_long_failure_hands_over_to_a_saturated_pid_then_recovers() -> None:
    n_fail = 40  # longer than the 19 plan inputs left
    rows, fb, (plan, modes) = closed_loop(faulty("raise", FAIL_FROM + n_fail), 600)
    assert plan is not None and plan.size == 19
    s = fb.stats()
    assert s["fallback_plan_steps"] == 19
    assert s["fallback_pid_steps"] == n_fail - 19
    assert modes[FAIL_FROM + 19] == MODE_PID and modes[FAIL_FROM + n_fail] == MODE_INNER
    # the PID commands are what a fresh PID gives for the same measurements
    pid = make_controller("pid")
    pid.setup(ControlContext(P, T))
    pid.reset()
    for k in range(FAIL_FROM + 19, FAIL_FROM + n_fail):
        r = rows[k]
        obs = Observation(k, r[INDEX["t"]], r[INDEX["y_m"]], r[INDEX["dy_m"]], r[INDEX["phi"]], r[INDEX["dphi"]],
                          r[INDEX["ddphi"]], r[INDEX["F_s"]], r[INDEX["F_sr"]], 0.5, rows[k - 1, INDEX["F_m"]], None)  # type: ignore[arg-type]
        assert r[INDEX["F_m"]] == pytest.approx(min(max(pid.make_step(obs), -1500.0), 1500.0), rel=1e-12)
    assert np.all(np.abs(rows[:, INDEX["F_m"]]) <= P.F_m_max)
    # back on the NMPC the error is small again
    tail = rows[FAIL_FROM + n_fail + 100 :, INDEX["error"]]
    assert float(np.sqrt(np.mean(tail**2))) < 0.5


def test_controller_without_plan_goes_straight_to_pid() -> None:
    class Broken(NmpcController):
        name = ""

        def solve(self, obs: Observation) -> float:
            raise SolverError("always")

        def remaining_plan(self) -> None:
            return None

    rows, fb, _ = closed_loop(Broken(), 100)
    s = fb.stats()
    assert s["fallback_errors"] == 100 and s["fallback_pid_steps"] == 100
    assert np.all(np.abs(rows[:, INDEX["F_m"]]) <= P.F_m_max)


def test_wrapper_is_transparent_when_nothing_fails() -> None:
    plain = Simulation(SimulationConfig(P, traj_III(), alpha=0.5), make_controller("nmpc"))
    plain.setup(check_duration=1.0)
    a = plain.run(1.0)
    rows, fb, _ = closed_loop(make_controller("nmpc"), 200, budget_periods=100.0)
    np.testing.assert_array_equal(a, rows)
    s = fb.stats()
    assert s["fallback_events"] == 0 and s["solves"] == 200


def test_budget_is_checked() -> None:
    from exoassist.control.base import ControllerError

    with pytest.raises(ControllerError, match="budget_periods"):
        FallbackConfig(budget_periods=0.0)


def test_without_a_usable_pid_the_last_command_is_held() -> None:
    class Broken(NmpcController):
        name = ""

        def solve(self, obs: Observation) -> float:
            if obs.k >= 30:
                raise SolverError("from 30 on")
            return super().solve(obs)

    fb = FallbackController(Broken(), FallbackConfig(budget_periods=100.0), pid_config={"no_such_gain": 1.0})
    sim = Simulation(SimulationConfig(P, traj_III(), alpha=0.5), fb)
    sim.setup(check_duration=0.5)
    rows = sim.run(0.5)
    s = fb.stats()
    assert s["fallback_plan_steps"] == 19 and s["fallback_pid_steps"] == 0 and s["fallback_hold_steps"] == 100 - 49
    held = rows[49:, INDEX["F_m"]]
    assert np.all(held == rows[48, INDEX["F_m"]])
