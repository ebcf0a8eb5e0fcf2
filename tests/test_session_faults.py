"""Solver faults in a live session (issue 4): the session's controller is guarded by the fallback.

The session's simulation is built exactly as the service builds it (``spec.build_simulation``)
and its counters read as the stream reads them (``engine._events``).  Faults are injected into the
real NMPC's solve (it raises, answers NaN, or overruns the time budget); the fallback logic, the
plant and the NMPC stay real.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from exoassist.control import FallbackController, Observation
from exoassist.service.engine import _events
from exoassist.service.spec import SimSpec, build_simulation, check_controller
from exoassist.sim import INDEX

T = 0.005


def _nmpc_session() -> Any:
    spec = SimSpec("nmpc", check_controller("nmpc", {}), "III", 3.0, 0.5)
    sim = build_simulation(spec)
    assert isinstance(sim.controller, FallbackController), "a live session's controller must be guarded"
    return sim


def _raise(obs: Observation) -> float:
    raise RuntimeError("injected solver failure")


def _nan(obs: Observation) -> float:
    return math.nan


def _slow_factory(real: Callable[[Observation], float]) -> Callable[[Observation], float]:
    def slow(obs: Observation) -> float:
        time.sleep(2 * T)  # twice the budget of one control period
        return real(obs)
    return slow


@pytest.mark.parametrize("fault, counter", [("raise", "fallback_errors"), ("nan", "fallback_nans"),
                                            ("slow", "fallback_timeouts")])
def test_a_failing_solver_falls_back_inside_the_bounds_counts_and_carries_on(fault: str, counter: str) -> None:
    sim = _nmpc_session()
    inner = sim.controller.inner
    healthy = np.array([sim.make_step() for _ in range(200)])  # 1 s of good NMPC control
    real_solve = inner.solve
    n_fault = 40 if fault != "slow" else 10
    inner.solve = {"raise": _raise, "nan": _nan, "slow": _slow_factory(real_solve)}[fault]
    faulty = np.array([sim.make_step() for _ in range(n_fault)])
    events = _events(sim)
    inner.solve = real_solve
    after = np.array([sim.make_step() for _ in range(200)])

    lo, hi = sim.config.params.F_m_min, sim.config.params.F_m_max
    for rows in (healthy, faulty, after):
        assert np.all(np.isfinite(rows))
        assert np.all((rows[:, INDEX["F_m"]] >= lo) & (rows[:, INDEX["F_m"]] <= hi))
    # every faulty sample was counted, and a substitute command was used for each
    assert events[counter] == n_fault
    assert events["fallback_events"] == n_fault
    assert events["fallback_plan_steps"] + events["fallback_pid_steps"] + events["fallback_hold_steps"] == n_fault
    # the loop carried on: time advanced by exactly one period a sample, and tracking recovers
    t = np.concatenate([healthy, faulty, after])[:, INDEX["t"]]
    assert np.allclose(np.diff(t), T)
    err_healthy = float(np.sqrt(np.mean(healthy[100:, INDEX["error"]] ** 2)))
    err_after = float(np.sqrt(np.mean(after[100:, INDEX["error"]] ** 2)))
    assert err_after < max(5 * err_healthy, 1.0), (err_healthy, err_after)
    assert _events(sim)["fallback_mode"] == 0.0  # back on the NMPC


def test_the_shifted_plan_comes_before_the_pid() -> None:
    sim = _nmpc_session()
    inner = sim.controller.inner
    for _ in range(100):
        sim.make_step()
    inner.solve = _raise
    sim.make_step()
    first = _events(sim)
    for _ in range(2 * 20 + 5):  # longer than the n_p = 20 plan
        sim.make_step()
    later = _events(sim)
    assert first["fallback_plan_steps"] == 1 and first["fallback_pid_steps"] == 0
    assert later["fallback_pid_steps"] > 0


def test_a_spring_deflected_beyond_the_linkage_stops_the_simulation() -> None:
    """A finite but unphysical state (the spring deflected by more than d_1 + d_2) is divergence."""
    from exoassist.model import equations as eq
    from exoassist.sim import SimulationError

    sim = _nmpc_session()
    for _ in range(10):
        sim.make_step()
    p = sim.config.params
    phi = float(sim.config.trajectory.evaluate(np.array([sim.k * T]))[0][0])
    limit = p.d_1 + p.d_2
    sim.plant.set_state(float(eq.length_change(p, phi)) + 0.9 * limit, 0.0)
    sim._measure_now()  # the row of t_k from the state just set
    sim.make_step()  # 0.9 of the limit: still physical
    sim.plant.set_state(float(eq.length_change(p, phi)) + 1.1 * limit, 0.0)
    sim._measure_now()  # the row of t_k from the state just set
    with pytest.raises(SimulationError, match="deflection"):
        sim.make_step()
