"""The ``pid`` controller: its discrete law by hand, saturation, anti-windup, closed-loop tracking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exoassist.control import ControlContext, ControllerError, Observation, make_controller
from exoassist.model import builtin_trajectory, default_parameters
from exoassist.sim import INDEX, Simulation, SimulationConfig

P = default_parameters()
T = 0.005


class NoPreview:
    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        raise AssertionError("pid must not look ahead")


def obs(k: int, e: float) -> Observation:
    """An observation whose force error F_sr - F_s is ``e`` [N]."""
    return Observation(k=k, t=k * T, y_m=0.0, dy_m=0.0, phi=0.0, dphi=0.0, ddphi=0.0, F_s=10.0, F_sr=10.0 + e,
                       alpha=0.5, F_m_prev=0.0, preview=NoPreview())


def pid(params: object = P, **cfg: object):  # type: ignore[no-untyped-def]
    c = make_controller("pid", cfg)
    c.setup(ControlContext(params, T))  # type: ignore[arg-type]
    c.reset()
    return c


def test_proportional_integral_derivative_by_hand() -> None:
    c = pid(kp=2.0, ki=100.0, kd=0.1, tau_d=0.01)
    # k = 0, e = 1: P = 2, I = 100 * 0.005 * 1 = 0.5, D = 0 (no previous error)
    assert c.make_step(obs(0, 1.0)) == pytest.approx(2.5)
    # k = 1, e = 3: P = 6, I = 0.5 + 1.5 = 2.0, D = 0.1 / (0.01 + 0.005) * (3 - 1) = 13.3333
    assert c.make_step(obs(1, 3.0)) == pytest.approx(6.0 + 2.0 + 0.2 / 0.015)
    # k = 2, e = 3: P = 6, I = 3.5, D = (0.01 / 0.015) * 13.3333 + 0 = 8.8889 (the filter decays)
    assert c.make_step(obs(2, 3.0)) == pytest.approx(6.0 + 3.5 + (0.01 / 0.015) * (0.2 / 0.015))


def test_reset_forgets_integral_and_derivative() -> None:
    c = pid(kp=0.0, ki=100.0, kd=0.1)
    c.make_step(obs(0, 5.0))
    c.make_step(obs(1, 50.0))
    c.reset()
    assert c.make_step(obs(0, 1.0)) == pytest.approx(0.5)


def test_output_saturates_at_the_parameter_limits() -> None:
    c = pid(kp=100.0, ki=0.0, kd=0.0)
    assert c.make_step(obs(0, 100.0)) == P.F_m_max
    assert c.make_step(obs(1, -100.0)) == P.F_m_min
    assert c.stats()["saturated_steps"] == 2.0


def windup_run(anti_windup: bool) -> list[float]:
    """50 samples of a large positive error (saturating), then 600 of a negative one."""
    c = pid(kp=10.0, ki=500.0, kd=0.0, anti_windup=anti_windup)
    out = [c.make_step(obs(k, 200.0)) for k in range(50)]
    out += [c.make_step(obs(50 + k, -20.0)) for k in range(600)]
    return out


def test_anti_windup_on_and_off_differ_under_saturation() -> None:
    plain, clamped = windup_run(False), windup_run(True)
    assert all(f == P.F_m_max for f in plain[:50]) and all(f == P.F_m_max for f in clamped[:50])
    # Plain: the integral reaches 50 * 500 * 0.005 * 200 = 25000 N; with e = -20 it loses 50 N a step
    # and P = -200 N, so u < 1500 N once I < 1700 N: after (25000 - 1700) / 50 = 466 steps at e < 0.
    leave_plain = next(i for i, f in enumerate(plain) if f < P.F_m_max)
    assert leave_plain == 50 + 466
    # Clamped: saturated from the first sample on (u = 2000 + 5 N > 1500 N with e > 0), so the integral
    # never grows; at e = -20 N: u = -200 - 50 = -250 N at once.
    assert clamped[50] == pytest.approx(-250.0)
    c = pid(kp=10.0, ki=500.0, kd=0.0, anti_windup=True)
    for k in range(50):
        c.make_step(obs(k, 200.0))
    assert c.stats()["integral_N"] == 0.0
    assert c.stats()["clamped_steps"] == 50.0


def test_config_is_checked() -> None:
    with pytest.raises(ControllerError, match="kp"):
        make_controller("pid", {"kp": -1.0})
    with pytest.raises(ControllerError, match="anti_windup"):
        make_controller("pid", {"anti_windup": 1})
    with pytest.raises(ControllerError, match="gain"):
        make_controller("pid", {"gain": 1.0})


def closed_loop(name: str, cfg: dict[str, object], traj: str = "I", duration: float = 4.0, alpha: float = 0.5,
                params: object = P, omega: float | None = None) -> np.ndarray:
    sim = Simulation(SimulationConfig(params, builtin_trajectory(traj, omega), alpha=alpha),  # type: ignore[arg-type]
                     make_controller(name, cfg))
    return sim.run(duration)


def rms_error(rows: np.ndarray, after: float = 1.0) -> float:
    m = rows[:, INDEX["t"]] >= after
    return float(np.sqrt(np.mean(rows[m, INDEX["error"]] ** 2)))


def test_default_pid_tracks_traj_I_far_better_than_none() -> None:
    e_pid = rms_error(closed_loop("pid", {}))
    e_none = rms_error(closed_loop("none", {}))
    assert e_none > 30.0  # the passive spring does not produce F_sr
    assert e_pid < 0.05 * e_none


@settings(max_examples=6, deadline=None)
@given(
    kp=st.floats(0.0, 200.0), ki=st.floats(0.0, 1e4), kd=st.floats(0.0, 1.0), anti_windup=st.booleans(),
    traj=st.sampled_from(["I", "II", "III"]), alpha=st.floats(0.0, 1.0), f_max=st.floats(50.0, 1500.0),
)
def test_pid_never_leaves_the_bounds(kp: float, ki: float, kd: float, anti_windup: bool, traj: str, alpha: float,
                                     f_max: float) -> None:
    params = dataclasses.replace(P, F_m_min=-f_max, F_m_max=f_max)
    rows = closed_loop("pid", dict(kp=kp, ki=ki, kd=kd, anti_windup=anti_windup), traj, 0.6, alpha, params)
    F_m = rows[:, INDEX["F_m"]]
    assert np.all(np.isfinite(rows))
    assert np.all(F_m <= f_max) and np.all(F_m >= -f_max)


def test_anti_windup_changes_the_closed_loop_when_saturated() -> None:
    """Traj.III with the limits cut to +-150 N: the plain PID saturates; clamping changes the response."""
    params = dataclasses.replace(P, F_m_min=-150.0, F_m_max=150.0)
    plain = closed_loop("pid", {"anti_windup": False}, "III", 4.0, 0.5, params)
    clamped = closed_loop("pid", {"anti_windup": True}, "III", 4.0, 0.5, params)
    sat = np.mean(np.abs(plain[:, INDEX["F_m"]]) >= 150.0 - 1e-9)
    assert sat > 0.05
    assert np.max(np.abs(plain[:, INDEX["F_m"]] - clamped[:, INDEX["F_m"]])) > 10.0
