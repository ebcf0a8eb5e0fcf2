"""The ``dmc`` controller: its dynamic matrices against the plant, the QP, bounds, tracking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exoassist.control import ControlContext, ControllerError, Observation, make_controller
from exoassist.control.dmc import DmcConfig, build_dmc_matrices
from exoassist.model import builtin_trajectory, default_parameters
from exoassist.model import equations as eq
from exoassist.model.plant import SeaPlant
from exoassist.sim import INDEX, Simulation, SimulationConfig, TrajectoryPreview

P = default_parameters()
T = 0.005


def test_config_checks() -> None:
    with pytest.raises(ControllerError, match="n_u"):
        make_controller("dmc", {"n_p": 5, "n_u": 6})
    with pytest.raises(ControllerError, match="n_p"):
        make_controller("dmc", {"n_p": 2.5})
    with pytest.raises(ControllerError, match="preview"):
        make_controller("dmc", {"preview": "oracle"})
    with pytest.raises(ControllerError, match="lam"):
        make_controller("dmc", {"lam": -1.0})


def test_dynamic_matrix_structure_and_dc_gain() -> None:
    """G is the lower-triangular Toeplitz matrix of Eq. (18); with the arm still, F_s -> F_m in steady state."""
    n_p, n_u = 120, 4
    mats = build_dmc_matrices(P, T, n_p, n_u, 0.005)
    x = np.array([0.0, 0.3])  # sliding fast: the smooth friction is flat, so the model is nearly linear
    d = np.full(n_p + 1, -P.K_s * 0.0)
    G, D, Y_u, dY_d, F, F_s_model = (np.asarray(v) for v in mats(x, 0.0, d, 0.0))
    assert F_s_model.item() == pytest.approx(P.B_s * 0.3)  # Eq. (16) at y_m = 0, y_m' = 0.3, F_sd = 0
    assert G.shape == (n_p, n_u) and D.shape == (n_p, n_p)
    g = G[:, 0]
    for j in range(1, n_u):
        assert G[j:, j] == pytest.approx(g[: n_p - j], rel=1e-12)
        assert np.all(G[:j, j] == 0.0)
    # first coefficient by hand: y_m = T^2/(2 M_m), y_m' = T/M_m for a unit force held over T (|A T| << 1):
    # g_1 ~ K_s T^2/(2 M_m) + B_s T/M_m = 30000*2.5e-5/80 + 50*0.005/40 = 0.009375 + 0.00625 = 0.0156
    assert g[0] == pytest.approx(0.0156, rel=0.1)
    # unit step of F_m against the spring (arm fixed): F_s -> 1 N after the transient (0.6 s)
    assert g[-1] == pytest.approx(1.0, abs=0.02)
    # a step of the disturbance: F_s = F_sn + F_sd jumps by 1, the motor then yields and F_sn -> -1
    assert D[0, 0] == pytest.approx(1.0, abs=0.05)
    assert D[-1, 0] == pytest.approx(0.0, abs=0.02)
    assert np.all(dY_d == 0.0)
    assert F == pytest.approx(Y_u)


def plant_response(x0: np.ndarray, F_m: np.ndarray, traj: object, t0: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """F_s and y_m' at t0 + T, ..., t0 + n T from the real plant with F_m held per period."""
    plant = SeaPlant(P, T)
    plant.setup()
    plant._x = np.array(x0, dtype=float)  # start from the given state
    out, vel = [], []
    for i in range(n):
        ts = t0 + i * T + plant.substep_offsets
        phi, dphi, _ = traj.evaluate(ts)  # type: ignore[attr-defined]
        st_ = plant.make_step(float(F_m[i]), phi, dphi)
        out.append(float(eq.spring_force(P, st_.y_m, st_.dy_m, phi[-1], dphi[-1])))
        vel.append(st_.dy_m)
    return np.array(out), np.array(vel)


@pytest.mark.parametrize(("traj_name", "t0", "dv", "u_prev"),
                         [("I", 0.6, 0.2, 700.0), ("III", 0.6, 0.15, 300.0), ("III", 0.3, 0.1, 300.0)])
def test_prediction_eq_22_matches_the_plant(traj_name: str, t0: float, dv: float, u_prev: float) -> None:
    """F_s_hat = G dF_m + Y_u + D dY_d (Eqs. 22-23) against the nonlinear plant (implicit Euler, true dry
    friction), from a state where the motor keeps sliding one way over the horizon (the linearised friction
    is only valid until y_m' changes sign)."""
    traj = builtin_trajectory(traj_name)
    n_p, n_u = 20, 5
    mats = build_dmc_matrices(P, T, n_p, n_u, 0.005)
    phi, dphi, _ = traj.evaluate(t0 + T * np.arange(n_p + 1))
    x0 = np.array([float(eq.length_change(P, phi[0])) + 0.002,
                   float(eq.length_change_rate(P, phi[0], dphi[0])) + dv])
    d = np.array([float(eq.disturbance_force(P, a, b)) for a, b in zip(phi, dphi, strict=True)])
    F_s0 = float(eq.spring_force(P, x0[0], x0[1], phi[0], dphi[0]))
    du = np.array([30.0, -10.0, 5.0, 0.0, -20.0])
    G, D, Y_u, dY_d, F, _ = (np.asarray(v) for v in mats(x0, u_prev, d, F_s0))
    assert F.ravel() == pytest.approx((Y_u + D @ dY_d).ravel(), rel=1e-12)  # Eq. (23)
    pred = (G @ du).ravel() + F.ravel()  # Eq. (22)
    u_seq = u_prev + np.concatenate((np.cumsum(du), np.full(n_p - n_u, du.sum())))
    actual, v = plant_response(x0, u_seq, traj, t0, n_p)
    assert np.all(v > 0.05)  # the scenario: sliding throughout
    scale = np.ptp(np.concatenate(([F_s0], actual)))
    assert scale > 50.0
    assert np.max(np.abs(pred - actual)) < 0.01 * scale, (pred - actual)
    # the disturbance term D|k dY_d (the arm's motion) is much larger than the prediction error: it matters
    assert np.max(np.abs(D @ dY_d)) > 5 * np.max(np.abs(pred - actual))


class FixedPreview:
    def __init__(self, traj: object) -> None:
        self.p = TrajectoryPreview(traj, 0.5, P)  # type: ignore[arg-type]

    def sample(self, times: np.ndarray):  # type: ignore[no-untyped-def]
        return self.p.sample(times)


def observation(params: object, t: float, x: np.ndarray, F_m_prev: float, traj: object) -> Observation:
    phi, dphi, ddphi = (float(v[0]) for v in traj.evaluate(np.array([t])))  # type: ignore[attr-defined]
    F_s = float(eq.spring_force(params, x[0], x[1], phi, dphi))
    F_sr = float(eq.reference_force(params, 0.5, phi, dphi, ddphi))
    return Observation(k=0, t=t, y_m=float(x[0]), dy_m=float(x[1]), phi=phi, dphi=dphi, ddphi=ddphi, F_s=F_s,
                       F_sr=F_sr, alpha=0.5, F_m_prev=F_m_prev, preview=FixedPreview(traj))


def qp_parts(c: object, o: Observation) -> tuple[np.ndarray, ...]:
    m = c.qp_matrices(o)  # type: ignore[attr-defined]
    return tuple(m[k] for k in ("H", "g", "lba", "uba", "F", "G", "r"))


def recorded_observations(cfg: dict[str, object], traj: str, duration: float, params: object = P) -> list[Observation]:
    """The observations a dmc saw in a closed loop (realistic states to test one step on)."""
    ctrl = make_controller("dmc", cfg)
    seen: list[Observation] = []
    step = ctrl.make_step

    def spy(o: Observation) -> float:
        seen.append(o)
        return step(o)

    ctrl.make_step = spy  # type: ignore[method-assign]
    Simulation(SimulationConfig(params, builtin_trajectory(traj), alpha=0.5), ctrl).run(duration)  # type: ignore[arg-type]
    return seen


def test_inactive_bounds_give_eq_21() -> None:
    """Far from the limits the QP's move is Eq. (21): (delta G'G + lam I)^-1 delta G'(F_sr - F)."""
    cfg = {"lam": 1e-4, "delta": 2.0}
    o = recorded_observations(cfg, "III", 0.8)[-1]
    c = make_controller("dmc", cfg)
    c.setup(ControlContext(P, T))
    H, g, lba, uba, F, G, r = qp_parts(c, o)
    n_u = G.shape[1]
    # Eq. (19) assembled as 1/2 dU' H dU + g' dU: H = 2 (delta G'G + lam I), g = 2 delta G'(F - F_sr)
    assert H == pytest.approx(2.0 * (2.0 * G.T @ G + 1e-4 * np.eye(n_u)), rel=1e-12)
    assert g.ravel() == pytest.approx(2.0 * 2.0 * G.T @ (F.ravel() - r.ravel()), rel=1e-9, abs=1e-9)
    assert lba.ravel() == pytest.approx(np.full(n_u, P.F_m_min - o.F_m_prev))
    assert uba.ravel() == pytest.approx(np.full(n_u, P.F_m_max - o.F_m_prev))
    du21 = np.linalg.solve(2.0 * G.T @ G + 1e-4 * np.eye(G.shape[1]), 2.0 * G.T @ (r.ravel() - F.ravel()))
    assert np.all(np.abs(o.F_m_prev + np.cumsum(du21)) < 1000.0)  # bounds inactive
    assert np.max(np.abs(du21)) > 1.0  # and a real move
    F_m = c.make_step(o)
    assert F_m == pytest.approx(o.F_m_prev + du21[0], rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_qp_solvers_agree(solver: str) -> None:
    """The same step, solved by another CasADi conic plugin, gives the same move (active bounds too)."""
    params = dataclasses.replace(P, F_m_min=-200.0, F_m_max=200.0)
    seen = recorded_observations({"lam": 1e-6}, "III", 0.5, params)
    moves = {}
    for name in ("qrqp", solver):
        c = make_controller("dmc", {"lam": 1e-6, "qp_solver": name})
        c.setup(ControlContext(params, T))
        moves[name] = np.array([c.make_step(o) for o in seen[::5]])
        assert c.stats()["qp_failures"] == 0.0
    assert np.any(np.abs(moves["qrqp"]) == 200.0)  # some steps on the limit
    assert moves[solver] == pytest.approx(moves["qrqp"], abs=1e-3 * 200.0)


def cost(du: np.ndarray, H: np.ndarray, g: np.ndarray) -> float:
    return float(0.5 * du @ H @ du + g.ravel() @ du)


def test_active_bounds_are_a_real_qp_not_clipping() -> None:
    """With tight limits the QP's solution is feasible and better than Eq. (21) clipped into the limits."""
    params = dataclasses.replace(P, F_m_min=-60.0, F_m_max=60.0)
    c = make_controller("dmc", {"lam": 1e-6})
    c.setup(ControlContext(params, T))
    traj = builtin_trajectory("III")
    t = 0.45
    phi, dphi, _ = traj.evaluate(np.array([t]))
    x = np.array([float(eq.length_change(params, phi[0])), float(eq.length_change_rate(params, phi[0], dphi[0]))])
    o = observation(params, t, x, 55.0, traj)
    H, g, lba, uba, _, G, _ = qp_parts(c, o)
    n_u = G.shape[1]
    assert lba.ravel() == pytest.approx(np.full(n_u, -60.0 - 55.0)) and uba.ravel() == pytest.approx(np.full(n_u, 5.0))
    du_unc = np.linalg.solve(H, -g.ravel())  # Eq. (21)
    assert np.any(55.0 + np.cumsum(du_unc) > 60.0 + 1.0) or np.any(55.0 + np.cumsum(du_unc) < -61.0)
    F_m = c.make_step(o)
    du_qp = c.planned_moves  # type: ignore[attr-defined]
    F_seq = 55.0 + np.cumsum(du_qp)
    assert np.all(F_seq <= 60.0 + 1e-6) and np.all(F_seq >= -60.0 - 1e-6)
    assert -60.0 <= F_m <= 60.0
    # clip the unconstrained plan into the limits (a feasible plan) and compare costs
    F_clip = np.clip(55.0 + np.cumsum(du_unc), -60.0, 60.0)
    du_clip = np.diff(np.concatenate(([55.0], F_clip)))
    assert cost(du_qp, H, g) < cost(du_clip, H, g) - 1e-6 * abs(cost(du_clip, H, g))
    assert n_u == 5
    assert c.stats()["steps_with_active_bounds"] == 1.0


def closed_loop(cfg: dict[str, object], traj: str = "I", duration: float = 4.0, alpha: float = 0.5,
                params: object = P, omega: float | None = None, mismatch: dict[str, float] | None = None,
                name: str = "dmc") -> tuple[np.ndarray, object]:
    ctrl = make_controller(name, cfg)
    sim = Simulation(SimulationConfig(params, builtin_trajectory(traj, omega), alpha=alpha,  # type: ignore[arg-type]
                                      mismatch=mismatch or {}), ctrl)
    return sim.run(duration), ctrl


def rms_error(rows: np.ndarray, after: float = 1.0) -> float:
    m = rows[:, INDEX["t"]] >= after
    return float(np.sqrt(np.mean(rows[m, INDEX["error"]] ** 2)))


@pytest.mark.parametrize("preview", ["known", "hold"])
def test_dmc_tracks_traj_I_far_better_than_none(preview: str) -> None:
    rows, ctrl = closed_loop({"preview": preview})
    none_rows, _ = closed_loop({}, name="none")
    e_dmc, e_none = rms_error(rows), rms_error(none_rows)
    assert e_none > 30.0
    assert e_dmc < 0.01 * e_none, (e_dmc, e_none)
    assert ctrl.stats()["qp_failures"] == 0.0  # type: ignore[attr-defined]


def test_dmc_with_model_mismatch_still_tracks() -> None:
    """10 % error in the spring and motor parameters: the DMC output correction removes the offset."""
    rows, _ = closed_loop({}, "I", 4.0, mismatch={"K_s": 0.1, "M_m": -0.1, "B_m": 0.1, "F_cm": 0.2})
    none_rows, _ = closed_loop({}, name="none")
    assert rms_error(rows) < 0.05 * rms_error(none_rows)


@settings(max_examples=5, deadline=None)
@given(
    traj=st.sampled_from(["I", "II", "III"]), alpha=st.floats(0.0, 1.0), omega=st.floats(0.5, 6.0),
    f_max=st.floats(40.0, 1500.0), k_scale=st.floats(0.5, 2.0), lam=st.floats(1e-7, 1e-2),
    preview=st.sampled_from(["known", "hold"]),
)
def test_dmc_never_leaves_the_bounds(traj: str, alpha: float, omega: float, f_max: float, k_scale: float,
                                     lam: float, preview: str) -> None:
    params = dataclasses.replace(P, F_m_min=-f_max, F_m_max=f_max, K_s=P.K_s * k_scale)
    rows, ctrl = closed_loop({"lam": lam, "preview": preview, "n_p": 10, "n_u": 3}, traj, 0.5, alpha, params,
                             omega if traj == "I" else None)
    F_m = rows[:, INDEX["F_m"]]
    assert np.all(np.isfinite(rows))
    assert np.all(F_m <= f_max) and np.all(F_m >= -f_max)
    assert ctrl.stats()["qp_failures"] == 0.0  # type: ignore[attr-defined]


def test_dmc_config_roundtrip() -> None:
    cfg = DmcConfig(n_p=30, n_u=6, lam=1e-3)
    assert DmcConfig.from_mapping(cfg.as_dict()) == cfg
    assert {f.name for f in DmcConfig.tunable()} == {"n_u", "lam"}


def test_kkt_certificate() -> None:
    """kkt_residuals is ~0 at a QP's optimum and flags a wrong point, a wrong sign and infeasibility."""
    import casadi as ca

    from exoassist.control.dmc import kkt_residuals

    # By hand: min 1/2 x'x - 3 x_0 s.t. -1 <= x_0 <= 1, -1 <= x_0 + x_1 <= 1 (A = [[1, 0], [1, 1]]).
    # The free optimum (3, 0) is cut to x = (1, 0); stationarity x + g + A' lam = 0 gives
    # x_1 + lam_1 = 0 -> lam_1 = 0 and x_0 - 3 + lam_0 + lam_1 = 0 -> lam_0 = 2 (> 0: upper bound).
    H, g = ca.DM.eye(2), ca.DM([-3.0, 0.0])
    A = ca.DM([[1.0, 0.0], [1.0, 1.0]])
    lb, ub = ca.DM([-1.0, -1.0]), ca.DM([1.0, 1.0])
    f = ca.Function("k", [], [kkt_residuals(H, g, A, lb, ub, ca.DM([1.0, 0.0]), ca.DM([2.0, 0.0]))])
    assert np.max(np.asarray(f()["o0"])) < 1e-15
    bad_point = np.asarray(kkt_residuals(H, g, A, lb, ub, ca.DM([0.9, 0.0]), ca.DM([2.0, 0.0]))).ravel()
    assert bad_point[0] > 1e-3  # not stationary
    wrong_sign = np.asarray(kkt_residuals(H, g, A, lb, ub, ca.DM([1.0, 0.0]), ca.DM([-2.0, 0.0]))).ravel()
    assert max(wrong_sign) > 1e-3
    infeasible = np.asarray(kkt_residuals(H, g, A, lb, ub, ca.DM([3.0, 0.0]), ca.DM([0.0, 0.0]))).ravel()
    assert infeasible[1] > 1e-3


def test_a_failed_solve_holds_the_last_command_and_is_counted() -> None:
    seen = recorded_observations({}, "III", 0.3)
    c = make_controller("dmc", {})
    c.setup(ControlContext(P, T))
    assert c.make_step(seen[10]) != seen[10].F_m_prev
    c._fast.call = lambda: 1  # type: ignore[attr-defined]  # the compiled call reports an error
    assert c.make_step(seen[11]) == seen[11].F_m_prev
    assert c.stats()["qp_failures"] == 1.0
    assert c.last_prediction is None  # type: ignore[attr-defined]


def test_compiled_and_casadi_evaluation_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled C step and CasADi's own evaluation of the same Function give the same moves."""
    seen = recorded_observations({}, "III", 0.4)[::7]
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("EXOASSIST_NO_COMPILE", flag)
        c = make_controller("dmc", {})
        c.setup(ControlContext(P, T))
        out[flag] = np.array([c.make_step(o) for o in seen])
        out[flag + "c"] = c.stats()["compiled"]
    assert out["1c"] == 0.0
    assert out["1"] == pytest.approx(out["0"], abs=1e-7)


def test_controller_free_response_equals_eq_23() -> None:
    """The controller's F (by recursion) equals Y_u + D|k dY_d built from the explicit matrices."""
    o = recorded_observations({}, "III", 0.6)[-1]
    c = make_controller("dmc", {})
    c.setup(ControlContext(P, T))
    m = c.qp_matrices(o)  # type: ignore[attr-defined]
    times = o.t + T * np.arange(0, 21)
    phi, dphi, _, F_sr = o.preview.sample(times)
    d = np.array([float(eq.disturbance_force(P, a, b)) for a, b in zip(phi, dphi, strict=True)])
    d[0] = float(eq.disturbance_force(P, o.phi, o.dphi))
    G, D, Y_u, dY_d, F, _ = (np.asarray(v) for v in build_dmc_matrices(P, T, 20, 5, 0.005)(
        np.array([o.y_m, o.dy_m]), o.F_m_prev, d, o.F_s))
    assert m["F"].ravel() == pytest.approx((Y_u + D @ dY_d).ravel(), rel=1e-9, abs=1e-9)
    assert F.ravel() == pytest.approx((Y_u + D @ dY_d).ravel(), rel=1e-12)
    assert m["G"] == pytest.approx(G, rel=1e-12)
    assert m["r"].ravel() == pytest.approx(F_sr[1:], rel=1e-12)  # Eq. (13) of the planned motion
