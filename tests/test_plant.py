"""The actuator plant (implicit Euler + Moreau dry friction), the fused closed-loop step and compiled calls."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from exoassist.control.base import make_controller
from exoassist.model import equations as eq
from exoassist.model.compiled import compile_function
from exoassist.model.numeric import outputs_function, param_vector
from exoassist.model.params import default_parameters
from exoassist.model.plant import (
    SeaPlant,
    harmonic_coefficients,
    harmonic_count,
    motion_function,
    plant_step_function,
)
from exoassist.model.trajectory import harmonic_sum, traj_I, traj_II, traj_III
from exoassist.sim.columns import INDEX
from exoassist.sim.simulation import Simulation, SimulationConfig

P = default_parameters()  # M_m 40 kg, B_m 800 N s/m, K_s 30000 N/m, B_s 50 N s/m, F_cm 30 N
H = 2.5e-4  # one plant sub-step [s]


def one_substep(y0: float, v0: float, F_m: float, phi: float = 0.0, dphi: float = 0.0) -> tuple[float, float]:
    f = plant_step_function(1, H)
    x1 = np.asarray(f([y0, v0], F_m, phi, dphi, param_vector(P))).ravel()
    return float(x1[0]), float(x1[1])


def dL(phi: float) -> float:
    return float(eq.length_change(P, phi))


# -- hand-worked sub-steps -------------------------------------------------------------------------------
def test_sticking_when_friction_balances_the_other_forces() -> None:
    # Spring 0.5 mm compressed beyond the arm's length change: F_s = 30000 * 0.0005 = 15 N; at rest
    # b = F_m - F_s = 40 - 15 = 25 N <= F_cm = 30 N, so the nut sticks: v1 = 0 exactly, y unchanged.
    y0 = dL(0.0) + 0.0005
    y1, v1 = one_substep(y0, 0.0, 40.0)
    assert v1 == 0.0
    assert y1 == y0
    # b = -14 N (pulling the other way, |b| < 30 N): still stuck
    assert one_substep(y0, 0.0, 1.0)[1] == 0.0


def test_breakaway_just_beyond_friction() -> None:
    # b = F_m - F_s = 45.1 - 15 = 30.1 N > F_cm: slides with v1 = (b - F_cm) / A, A = M/h + B_m + B_s + K_s h
    y0 = dL(0.0) + 0.0005
    A = 40 / H + 800 + 50 + 30000 * H  # 160857.5 N s/m
    y1, v1 = one_substep(y0, 0.0, 45.1)
    assert v1 == pytest.approx(0.1 / A, rel=1e-9)
    assert y1 == pytest.approx(y0 + H * 0.1 / A, rel=1e-12)


def test_free_sliding_matches_the_implicit_euler_step() -> None:
    # v0 = 0.1 m/s, spring stretched 1 mm (F_s(y0) = 30 N), F_m = 1000 N, arm at rest (dL' = 0):
    # b = M v0/h + F_m - K_s (y0 - dL) = 16000 + 1000 - 30 = 16970 N > F_cm, so
    # v1 = (16970 - 30) / 160857.5 = 0.105311... m/s and y1 = y0 + h v1.
    y0 = dL(0.0) + 0.001
    y1, v1 = one_substep(y0, 0.1, 1000.0)
    assert v1 == pytest.approx(16940.0 / 160857.5, rel=1e-12)
    assert y1 == pytest.approx(y0 + H * 16940.0 / 160857.5, rel=1e-12)
    # sliding backwards: friction opposes the motion, b = -16000 - 1000 - 30 = -17030 N
    _, v1n = one_substep(y0, -0.1, -1000.0)
    assert v1n == pytest.approx((-17030.0 + 30.0) / 160857.5, rel=1e-12)


def test_no_chatter_at_rest_and_exact_stop() -> None:
    # Balanced forces with a small initial velocity: the nut decelerates, stops exactly and stays
    # stopped; the velocity never changes sign (no chattering around v = 0).
    plant = SeaPlant(P, 0.005)
    plant.setup()
    phi = np.zeros(plant.n_sub)
    y0 = dL(0.0)
    plant.set_state(y0, 0.002)
    v = []
    for _ in range(200):
        F_s = float(eq.spring_force(P, plant.state.y_m, plant.state.dy_m, 0.0, 0.0))
        v.append(plant.make_step(F_s, phi, phi).dy_m)
    v_arr = np.array(v)
    assert np.all(v_arr >= 0.0)
    assert np.all(v_arr[20:] == 0.0)
    assert np.all(np.diff(v_arr) <= 0.0)  # monotone deceleration


def test_held_force_inside_friction_band_never_moves() -> None:
    plant = SeaPlant(P, 0.005)
    plant.setup()
    plant.set_state(dL(0.0), 0.0)
    phi = np.zeros(plant.n_sub)
    for F_m in (29.0, -29.0, 0.0, 15.0):
        for _ in range(50):
            st = plant.make_step(F_m, phi, phi)
            assert st.dy_m == 0.0
            assert st.y_m == dL(0.0)


# -- start of a run ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("traj", [traj_I(), traj_II(), traj_III(), traj_I(5.0)], ids=lambda t: t.name)
def test_spring_starts_unloaded(traj: object) -> None:
    sim = Simulation(SimulationConfig(P, traj, alpha=0.5), make_controller("none"))  # type: ignore[arg-type]
    sim.setup(check_duration=0.1)
    row = sim.make_step()
    assert abs(row[INDEX["F_s"]]) < 1e-9
    assert row[INDEX["t"]] == 0.0
    assert row[INDEX["error"]] == row[INDEX["F_sr"]] - row[INDEX["F_s"]]


# -- the fused fast step reproduces the plain loop ------------------------------------------------------
def reference_rows(traj: object, controller: str, n: int, alpha: float = 0.5) -> np.ndarray:
    """The closed loop written plainly: numpy trajectory, outputs_function, SeaPlant.make_step."""
    from exoassist.control.base import ControlContext, Observation, clip

    sim_cfg = SimulationConfig(P, traj, alpha=alpha)  # type: ignore[arg-type]
    ctrl = make_controller(controller)
    ctx = ControlContext(sim_cfg.params_est, sim_cfg.control_period)
    ctrl.setup(ctx)
    ctrl.reset()
    plant = SeaPlant(P, sim_cfg.control_period)
    plant.setup()
    phi0, dphi0, _ = traj.evaluate(np.array([0.0]))  # type: ignore[attr-defined]
    plant.reset(float(phi0[0]), float(dphi0[0]))
    out = outputs_function()
    pv = param_vector(P)
    rows, F_prev = [], 0.0
    for k in range(n):
        t = k * sim_cfg.control_period
        times = t + np.concatenate(([0.0], plant.substep_offsets))
        ph, dph, ddph = traj.evaluate(times)  # type: ignore[attr-defined]
        st = plant.state
        F_s, F_sr, tau_req, tau_e, tau_h, _, _ = (float(v) for v in out(ph[0], dph[0], ddph[0], st.y_m, st.dy_m,
                                                                        alpha, pv, pv))
        obs = Observation(k, t, st.y_m, st.dy_m, float(ph[0]), float(dph[0]), float(ddph[0]), F_s, F_sr, alpha,
                          F_prev, None)  # type: ignore[arg-type]
        F_m = clip(ctrl.make_step(obs), ctx)
        rows.append([t, ph[0], dph[0], ddph[0], st.y_m, st.dy_m, F_m, F_s, F_sr, F_sr - F_s, tau_req, tau_e, tau_h])
        plant.make_step(F_m, ph[1:], dph[1:])
        F_prev = F_m
    return np.array(rows)


class Wrapped:
    """A trajectory the fast path cannot see through (forces the sampled path)."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.name = "wrapped"

    def evaluate(self, t: object) -> object:
        return self.inner.evaluate(t)  # type: ignore[attr-defined]


@pytest.mark.parametrize("controller", ["none", "pid"])
@pytest.mark.parametrize("traj", [traj_II(), traj_III(), Wrapped(traj_III())], ids=["II", "III", "sampled"])
def test_fast_step_equals_plain_loop(traj: object, controller: str) -> None:
    n = 300
    sim = Simulation(SimulationConfig(P, traj, alpha=0.5), make_controller(controller))  # type: ignore[arg-type]
    sim.setup(check_duration=2.0)
    fast = sim.run(n * 0.005)
    ref = reference_rows(traj, controller, n)
    np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)


def test_set_alpha_takes_effect_on_the_current_row() -> None:
    sim = Simulation(SimulationConfig(P, traj_III(), alpha=0.5), make_controller("none"))
    sim.setup(check_duration=1.0)
    sim.run(0.2)
    before = sim.make_step()
    sim.set_alpha(0.25)
    after_row = sim.make_step()
    # F_sr is linear in alpha: at the new sample it is half of what alpha 0.5 would give
    sim2 = Simulation(SimulationConfig(P, traj_III(), alpha=0.5), make_controller("none"))
    sim2.setup(check_duration=1.0)
    rows2 = sim2.run(0.21)
    assert rows2[-1, INDEX["F_s"]] == after_row[INDEX["F_s"]]
    assert after_row[INDEX["F_sr"]] == pytest.approx(0.5 * rows2[-1, INDEX["F_sr"]], rel=1e-12)
    assert before[INDEX["t"]] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="alpha"):
        sim.set_alpha(1.5)
    assert sim.config.alpha == 0.25


# -- compiled calls ----------------------------------------------------------------------------------------
def test_harmonic_motion_equals_the_trajectory() -> None:
    traj = harmonic_sum([(0.1, 2.0, 0.3), (0.05, 7.0, -1.0), (0.02, 0.5, 2.0)], offset=-0.4)
    n_harm = harmonic_count(traj)
    coeffs = harmonic_coefficients(traj)
    assert n_harm == 3 and coeffs is not None
    offsets = np.linspace(0.0, 0.3, 37)
    f = compile_function(motion_function(offsets.size, n_harm))
    f.input("t0")[0] = 12.345
    f.input("offsets")[:] = offsets
    f.input("coeffs")[:] = coeffs
    assert f.call() == 0
    for got, want in zip(f.outputs, traj.evaluate(12.345 + offsets), strict=True):
        np.testing.assert_array_equal(got, want)


def test_compiled_and_casadi_paths_agree(tmp_path: object, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EXOASSIST_CACHE", str(tmp_path))
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2, 2)
    f = ca.Function("cmp_test", [x, y], [ca.sin(x) * ca.trace(y), ca.mtimes(y, y)])
    fast = compile_function(f)
    slow = compile_function(f, compile=False)
    assert fast.compiled and not slow.compiled
    assert fast.info.library is not None and fast.info.library.parent == tmp_path
    args = (np.array([0.1, -2.0, 3.0]), np.array([[1.0, 2.0], [3.0, 4.0]]))
    for a, b in zip(fast(*args), slow(*args), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-15)
    np.testing.assert_allclose(fast(*args)[1], args[1] @ args[1])
    # a second build of an equal Function reuses the cached library
    again = compile_function(ca.Function("cmp_test", [x, y], [ca.sin(x) * ca.trace(y), ca.mtimes(y, y)]))
    assert again.info.library == fast.info.library and again.info.compile_seconds == 0.0


def test_no_compiler_falls_back_to_casadi(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EXOASSIST_NO_COMPILE", "1")
    plant = SeaPlant(dataclasses.replace(P, F_cm=10.0), 0.005)
    plant.setup()
    assert plant._fast is not None and not plant._fast.compiled
    monkeypatch.delenv("EXOASSIST_NO_COMPILE")
    plant2 = SeaPlant(dataclasses.replace(P, F_cm=10.0), 0.005)
    plant2.setup()
    assert plant2._fast is not None and plant2._fast.compiled
    phi = np.linspace(-0.5, -0.4, plant.n_sub)
    for p in (plant, plant2):
        p.set_state(dL(-0.5), 0.01)
    for F_m in (100.0, -300.0, 5.0):
        a, b = plant.make_step(F_m, phi, phi), plant2.make_step(F_m, phi, phi)
        assert a.y_m == pytest.approx(b.y_m, rel=1e-14) and a.dy_m == pytest.approx(b.dy_m, rel=1e-14, abs=1e-16)


def test_unwritable_cache_falls_back_to_a_temp_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("EXOASSIST_CACHE", str(blocker / "cache"))
    x = ca.SX.sym("x")
    f = compile_function(ca.Function("unwritable_cache_test", [x], [x * 3.0 + 1.0]))
    assert f.compiled and f.info.library is not None
    assert not str(f.info.library).startswith(str(blocker))
    assert f(2.0)[0] == 7.0
