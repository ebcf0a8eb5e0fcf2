"""The NMPC force controller: tracking, bounds, the prediction model, solvers, failures."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exoassist.control.base import ControlContext, ControllerError, Observation, make_controller
from exoassist.control.nmpc import NmpcController, SolverError, stable_eps
from exoassist.control.nmpc_model import Layout, rti_function
from exoassist.model import equations as eq
from exoassist.model.compiled import compile_function
from exoassist.model.params import Parameters, default_parameters
from exoassist.model.plant import SeaPlant
from exoassist.model.trajectory import builtin_trajectory, traj_II, traj_III
from exoassist.sim.columns import INDEX
from exoassist.sim.simulation import Simulation, SimulationConfig

P = default_parameters()
T = 0.005


def run(controller: str, config: dict[str, Any] | None = None, traj: Any = None, alpha: float = 0.5,
        duration: float = 3.0, params: Parameters = P, mismatch: dict[str, float] | None = None) -> tuple[np.ndarray, Any]:
    sim = Simulation(SimulationConfig(params, traj or traj_III(), alpha=alpha, mismatch=mismatch or {}),
                     make_controller(controller, config or {}))
    sim.setup(check_duration=duration)
    return sim.run(duration), sim


def rms_after_1s(rows: np.ndarray) -> float:
    e = rows[rows[:, INDEX["t"]] >= 1.0, INDEX["error"]]
    return float(np.sqrt(np.mean(e**2)))


# -- tracking ---------------------------------------------------------------------------------------------
def test_nmpc_error_far_below_passive_on_traj_III() -> None:
    rows_none, _ = run("none")
    rows_nmpc, sim = run("nmpc")
    e_none, e_nmpc = rms_after_1s(rows_none), rms_after_1s(rows_nmpc)
    assert e_none > 10.0  # the passive spring does not produce F_sr at all
    assert e_nmpc < 0.1  # N, known preview (the measurements note: ~0.1 N or better)
    assert e_nmpc < 0.01 * e_none
    st_ = sim.controller.stats()
    assert st_["solver_failures"] == 0 and st_["solves"] == len(rows_nmpc)


def test_hold_preview_tracks_too_but_worse_than_known() -> None:
    rows_hold, _ = run("nmpc", {"preview": "hold"})
    rows_known, _ = run("nmpc")
    e_hold, e_known = rms_after_1s(rows_hold), rms_after_1s(rows_known)
    assert e_hold < 1.0
    assert e_known < e_hold


def test_sqpmethod_reference_tracks() -> None:
    rows, sim = run("nmpc", {"solver": "sqpmethod", "sqp_iter": 5}, duration=1.5)
    assert rms_after_1s(rows) < 0.2
    assert sim.controller.stats()["solver_failures"] == 0


# -- bounds -------------------------------------------------------------------------------------------------
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    alpha=st.floats(0.0, 1.0),
    traj=st.sampled_from(["I", "II", "III"]),
    omega=st.floats(0.5, 8.0),
    limit=st.sampled_from([60.0, 200.0, 1500.0]),
    mismatch=st.dictionaries(st.sampled_from(["I_p", "m_p", "K_s", "M_m", "B_m", "F_cm"]), st.floats(-0.3, 0.3),
                             max_size=3),
    preview=st.sampled_from(["known", "hold"]),
)
def test_nmpc_never_leaves_the_bounds(alpha: float, traj: str, omega: float, limit: float,
                                      mismatch: dict[str, float], preview: str) -> None:
    params = dataclasses.replace(P, F_m_min=-limit, F_m_max=limit)
    rows, sim = run("nmpc", {"preview": preview}, traj=builtin_trajectory(traj, omega if traj == "I" else None),
                    alpha=alpha, duration=0.6, params=params, mismatch=mismatch)
    F_m = rows[:, INDEX["F_m"]]
    assert np.all(np.isfinite(F_m))
    assert np.all(F_m >= -limit) and np.all(F_m <= limit)
    assert sim.controller.stats()["solver_failures"] == 0


def test_tight_bounds_are_active_and_respected() -> None:
    params = dataclasses.replace(P, F_m_min=-80.0, F_m_max=80.0)
    rows, _ = run("nmpc", traj=traj_III(), alpha=1.0, duration=1.5, params=params)
    F_m = rows[:, INDEX["F_m"]]
    assert np.max(np.abs(F_m)) == pytest.approx(80.0)  # the bound is reached ...
    assert np.mean(np.abs(F_m) >= 80.0 - 1e-9) > 0.05  # ... often
    assert np.all(np.abs(F_m) <= 80.0)


# -- the optimal control problem ---------------------------------------------------------------------------
def state_after(duration: float, config: dict[str, Any] | None = None) -> tuple[Observation, Simulation]:
    _, sim = run("nmpc", config, duration=duration)
    r = sim._row
    obs = Observation(sim.k, r[0], r[4], r[5], r[1], r[2], r[3], r[7], r[8], 0.5, sim.F_m_prev, sim.preview)
    return obs, sim


def fresh(config: dict[str, Any], params: Parameters = P) -> NmpcController:
    c = make_controller("nmpc", config)
    assert isinstance(c, NmpcController)
    c.setup(ControlContext(params, T))
    c.reset()
    return c


def test_rti_converges_to_the_sqpmethod_solution() -> None:
    obs, _ = state_after(1.0)
    a, b = fresh({"sqp_iter": 10}), fresh({"solver": "sqpmethod", "sqp_iter": 10})
    a.solve(obs)
    b.solve(obs)
    np.testing.assert_allclose(a.prediction()["plan"], b.prediction()["plan"], atol=1e-3)  # N


def test_prediction_uses_the_reference_and_bounds() -> None:
    obs, sim = state_after(1.0)
    c = fresh({})
    c.solve(obs)
    pred = c.prediction()
    _, _, _, F_sr = sim.preview.sample(obs.t + T * np.arange(1, 21))
    np.testing.assert_allclose(pred["F_sr_pred"], F_sr, rtol=1e-12)  # Eq. (13) at the interval ends
    assert np.all(np.abs(pred["plan"]) <= P.F_m_max)
    assert np.max(np.abs(pred["F_s_pred"] - pred["F_sr_pred"])) < 0.05  # the plan tracks in prediction


class StagePreview:
    """A preview of Traj.III from t0 on; ``held=True`` holds the motion once per control interval."""

    def __init__(self, t0: float, held: bool) -> None:
        self.t0, self.held, self.traj = t0, held, traj_III()

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, ...]:
        tt = np.floor((times - self.t0) / T + 1e-9) * T + self.t0 if self.held else times
        phi, dphi, ddphi = self.traj.evaluate(tt)
        return phi, dphi, ddphi, np.zeros_like(phi)


def open_loop_prediction_error(held: bool) -> float:
    """max |predicted F_s - plant F_s| over the horizon, plan applied open loop, no dry friction."""
    params = dataclasses.replace(P, F_cm=0.0)
    traj, t0 = traj_III(), 1.0
    ph0, dph0, ddph0 = (float(v[0]) for v in traj.evaluate(np.array([t0])))
    y0, v0 = float(eq.length_change(params, ph0)) + 0.001, float(eq.length_change_rate(params, ph0, dph0))
    c = fresh({"sqp_iter": 5}, params)
    c.solve(Observation(200, t0, y0, v0, ph0, dph0, ddph0, 0.0, 0.0, 0.5, 0.0, StagePreview(t0, held)))
    pred = c.prediction()
    plant = SeaPlant(params, T, max_substep=1e-5)
    plant.setup()
    plant.set_state(y0, v0)
    err = 0.0
    for i, u in enumerate(pred["plan"]):
        t = t0 + i * T
        ph, dph, _ = traj.evaluate(t + plant.substep_offsets)
        s = plant.make_step(float(u), ph, dph)
        ph1, dph1, _ = traj.evaluate(np.array([t + T]))
        err = max(err, abs(float(eq.spring_force(params, s.y_m, s.dy_m, ph1[0], dph1[0])) - pred["F_s_pred"][i]))
    return err


def test_disturbance_enters_at_the_rk4_stage_times() -> None:
    # With the motion at every RK4 stage time the prediction follows a fine plant closely; holding it
    # once per interval (what the measurements note warns about) is an order of magnitude worse.
    stage, held = open_loop_prediction_error(False), open_loop_prediction_error(True)
    assert stage < 0.1  # N over the 20-interval horizon
    assert held > 5 * stage


def test_compiled_kernel_equals_casadi_evaluation() -> None:
    obs, _ = state_after(0.5)
    c = fresh({})
    c.solve(obs)
    k = c._kernel
    assert k is not None and k.compiled
    slow = compile_function(rti_function(20, 2, T), compile=False)
    for name in k.input_names:
        slow.input(name)[:] = k.input(name)
    k.call()
    slow.call()
    np.testing.assert_allclose(slow.output("plan"), k.output("plan"), rtol=1e-9, atol=1e-9)


# -- configuration ---------------------------------------------------------------------------------------
def test_config_is_checked() -> None:
    with pytest.raises(ControllerError, match="n_p"):
        make_controller("nmpc", {"n_p": 2})
    with pytest.raises(ControllerError, match="n_p"):
        make_controller("nmpc", {"n_p": 20.5})
    with pytest.raises(ControllerError, match="preview"):
        make_controller("nmpc", {"preview": "psychic"})
    with pytest.raises(ControllerError, match="lam"):
        make_controller("nmpc", {"lam": float("nan")})


def test_small_eps_is_raised_to_keep_rk4_stable() -> None:
    lay = Layout(20, 1, T)
    assert stable_eps(lay, P, 0.05) == 0.05
    e = stable_eps(lay, P, 1e-4)
    assert 1e-4 < e < 0.01
    c = fresh({"eps": 1e-4, "rk4_steps": 1, "solver": "sqpmethod"})
    assert c.stats()["eps_used"] == pytest.approx(e)
    with pytest.raises(ControllerError, match="rk4_steps"):
        fresh({"rk4_steps": 1}, dataclasses.replace(P, M_m=0.01))  # K_s / M_m far too stiff for 5 ms


# -- failures ----------------------------------------------------------------------------------------------
class FailingNmpc(NmpcController):
    name = ""  # not registered

    fail_from = 100
    fail_to = 110

    def solve(self, obs: Observation) -> float:
        if self.fail_from <= obs.k < self.fail_to:
            raise SolverError("injected")
        return super().solve(obs)


def test_nmpc_alone_falls_back_to_its_shifted_plan() -> None:
    ctrl = FailingNmpc()
    sim = Simulation(SimulationConfig(P, traj_III(), alpha=0.5), ctrl)
    sim.setup(check_duration=1.0)
    rows = sim.run(FailingNmpc.fail_from * T)
    plan = ctrl.remaining_plan()
    assert plan is not None and plan.size == 19
    more = sim.run((FailingNmpc.fail_to - FailingNmpc.fail_from) * T)
    np.testing.assert_array_equal(more[:, INDEX["F_m"]], plan[:10])
    after = sim.run(0.5)
    assert ctrl.stats()["solver_failures"] == 10
    assert np.all(np.abs(np.concatenate([rows, more, after])[:, INDEX["F_m"]]) <= P.F_m_max)
    assert rms_after_1s(np.concatenate([rows, more, after])) < 1.0


def test_two_trajectories_in_turn_reuse_the_controller() -> None:
    ctrl = make_controller("nmpc")
    for traj in (traj_III(), traj_II()):
        sim = Simulation(SimulationConfig(P, traj, alpha=0.5), ctrl)
        sim.setup(check_duration=1.5)
        assert rms_after_1s(sim.run(1.5)) < 0.2


@pytest.mark.parametrize("bad", [{"y_m": float("nan")}, {"y_m": 1e200}, {"F_m_prev": float("inf")}])
def test_non_finite_input_is_a_solver_failure_not_a_command(bad: dict[str, float]) -> None:
    obs, _ = state_after(0.5)
    c = fresh({})
    c.solve(obs)  # a good plan first
    plan = c.remaining_plan()
    assert plan is not None
    broken = dataclasses.replace(obs, k=obs.k + 1, **bad)
    with pytest.raises(SolverError):
        c.solve(broken)
    F = c.make_step(broken)
    assert F == plan[0]  # the shifted previous plan
    assert c.stats()["solver_failures"] == 1
