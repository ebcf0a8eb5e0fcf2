"""Trajectories: Eqs. (25)/(26) values and derivatives, the moment-arm check, the CSV trajectory."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from exoassist.model import (
    TrajectoryError,
    builtin_trajectory,
    check_trajectory,
    default_parameters,
    harmonic_sum,
    traj_I,
    traj_II,
    traj_III,
)
from exoassist.model.trajectory_csv import MIN_ROWS, load_csv_trajectory

P = default_parameters()
PI = math.pi


def test_traj_I_values_by_hand() -> None:
    # Eq. (25): phi = pi/6 (sin(w t + pi/2) - 1), w = 1: phi(0) = 0, phi(pi/2) = -pi/6, phi(pi) = -pi/3
    phi, dphi, ddphi = traj_I().evaluate(np.array([0.0, PI / 2, PI]))
    assert phi == pytest.approx([0.0, -PI / 6, -PI / 3], abs=1e-12)
    # phi' = pi/6 cos(t + pi/2) = -pi/6 sin t; phi'' = -pi/6 cos t
    assert dphi == pytest.approx([0.0, -PI / 6, 0.0], abs=1e-12)
    assert ddphi == pytest.approx([-PI / 6, 0.0, PI / 6], abs=1e-12)


def test_traj_III_is_traj_I_at_three_rad_per_s() -> None:
    t = np.linspace(0, 7, 71)
    for a, b in zip(traj_III().evaluate(t), traj_I(3.0).evaluate(t), strict=True):
        assert a == pytest.approx(b, abs=1e-12)
    # phi(pi/3) = pi/6 (sin(pi + pi/2) - 1) = -pi/3 at w = 3
    assert traj_III().evaluate(np.array([PI / 3]))[0] == pytest.approx([-PI / 3], abs=1e-12)


def eq26(t: float) -> float:
    """Eq. (26) as printed in the paper."""
    return -3 / 50 * (math.cos(3 * PI / 20 + 3 * t) + math.cos(PI / 40 + t / 3) + math.sin(11 * PI / 40 + 0.5 * t)
                      + math.sin(2 * PI / 5 + 2 * t) + math.sin(3 * PI / 20 + t))


def test_traj_II_matches_eq_26() -> None:
    t = np.linspace(0, 30, 301)
    phi, _, _ = traj_II().evaluate(t)
    assert phi == pytest.approx([eq26(x) for x in t], abs=1e-12)


@pytest.mark.parametrize("traj", [traj_I(), traj_I(2.2), traj_II(), traj_III(), harmonic_sum([(0.3, 1.7, 0.2), (0.1, 5.0, 1.0)], -0.2)],
                         ids=["I", "I-2.2", "II", "III", "harmonics"])
def test_derivatives_match_finite_differences(traj: object) -> None:
    h = 1e-5
    t = np.linspace(0.0, 12.0, 97)
    phi, dphi, ddphi = traj.evaluate(t)  # type: ignore[attr-defined]
    p_plus, d_plus, _ = traj.evaluate(t + h)  # type: ignore[attr-defined]
    p_minus, d_minus, _ = traj.evaluate(t - h)  # type: ignore[attr-defined]
    assert (p_plus - p_minus) / (2 * h) == pytest.approx(dphi, abs=1e-7)
    assert (d_plus - d_minus) / (2 * h) == pytest.approx(ddphi, abs=1e-6)
    assert (p_plus - 2 * phi + p_minus) / h**2 == pytest.approx(ddphi, abs=1e-3)


def test_builtin_trajectory_names_and_omega() -> None:
    assert builtin_trajectory("I").evaluate(np.array([PI]))[0] == pytest.approx([-PI / 3])
    assert builtin_trajectory("I", 2.0).evaluate(np.array([PI / 2]))[0] == pytest.approx([-PI / 3])
    with pytest.raises(TrajectoryError, match="unknown trajectory"):
        builtin_trajectory("IV")
    with pytest.raises(TrajectoryError, match="omega"):
        builtin_trajectory("I", -1.0)


@pytest.mark.parametrize("name", ["I", "II", "III"])
def test_paper_trajectories_pass_the_moment_arm_check(name: str) -> None:
    check_trajectory(builtin_trajectory(name), P, 30.0)


def test_harmonic_reaching_pi_over_2_is_refused() -> None:
    # phi = pi/2 sin(t) reaches pi/2 at t = pi/2, where cos(phi) = 0: the moment arm d_2 cos(phi) cos(psi)
    # vanishes and Eq. (13) would divide by zero.
    traj = harmonic_sum([(PI / 2, 1.0, 0.0)])
    with pytest.raises(TrajectoryError) as info:
        check_trajectory(traj, P, 5.0)
    msg = str(info.value)
    assert "moment arm" in msg and "vanishes" in msg
    # it names where: the first sample with |arm| < 1 mm, just before t = pi/2
    import re

    m = re.search(r"at t = ([0-9.]+) s", msg)
    assert m is not None and 1.4 < float(m.group(1)) <= PI / 2


def test_harmonic_crossing_pi_over_2_is_refused() -> None:
    with pytest.raises(TrajectoryError, match="moment arm"):
        check_trajectory(harmonic_sum([(2.0, 1.3, 0.0)]), P, 5.0)
    check_trajectory(harmonic_sum([(1.4, 1.3, 0.0)]), P, 5.0)  # stays below pi/2: accepted


def test_bad_harmonics_are_refused() -> None:
    with pytest.raises(TrajectoryError, match="at least one"):
        harmonic_sum([])
    with pytest.raises(TrajectoryError, match="amplitude"):
        harmonic_sum([(float("nan"), 1.0, 0.0)])
    with pytest.raises(TrajectoryError, match="omega"):
        harmonic_sum([(0.1, -2.0, 0.0)])


# ---------------------------------------------------------------------------------------- CSV

A, W, PH, OFF = PI / 6, 3.0, 0.3, -0.5


def sine(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (OFF + A * np.sin(W * t + PH), A * W * np.cos(W * t + PH), -A * W * W * np.sin(W * t + PH))


def write_csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "traj.csv"
    path.write_text(text, encoding="utf-8")
    return path


def sine_csv(tmp_path: Path, dt: float = 0.01, duration: float = 10.0, noise: float = 0.0, extra: bool = False) -> Path:
    t = np.arange(0.0, duration + 1e-9, dt)
    phi = sine(t)[0] + noise * np.random.default_rng(1).standard_normal(t.size)
    head = "phi,t,F_s" if extra else "t,phi"
    rows = [f"{float(p)!r},{float(x)!r},1.0" if extra else f"{float(x)!r},{float(p)!r}" for x, p in zip(t, phi, strict=True)]
    return write_csv(tmp_path, head + "\n" + "\n".join(rows) + "\n")


def test_csv_sine_recovers_derivatives(tmp_path: Path) -> None:
    """10 ms samples of (pi/6) sin(3t + 0.3) - 0.5: phi' within 2e-3 rad/s, phi'' within 0.1 rad/s^2
    everywhere (amplitudes 1.57 and 4.71), and 1e-5 / 1e-3 away from the ends."""
    traj = load_csv_trajectory(sine_csv(tmp_path))
    t = np.linspace(0.0, 10.0, 4001)
    got, want = traj.evaluate(t), sine(t)
    assert got[0] == pytest.approx(want[0], abs=1e-5)
    assert got[1] == pytest.approx(want[1], abs=2e-3)
    assert got[2] == pytest.approx(want[2], abs=0.1)
    inner = (t > 0.5) & (t < 9.5)
    assert got[1][inner] == pytest.approx(want[1][inner], abs=1e-5)
    assert got[2][inner] == pytest.approx(want[2][inner], abs=1e-3)


def test_csv_noise_is_smoothed(tmp_path: Path) -> None:
    """1e-4 rad of white noise (an encoder's resolution) must not make phi'' useless."""
    traj = load_csv_trajectory(sine_csv(tmp_path, noise=1e-4))
    t = np.linspace(0.5, 9.5, 2001)
    got, want = traj.evaluate(t), sine(t)
    assert np.max(np.abs(got[2] - want[2])) < 0.5  # amplitude of phi'' is 4.7 rad/s^2
    naive = np.gradient(np.gradient(sine(np.arange(0, 10, 0.01))[0] + 1e-4 * np.random.default_rng(1).standard_normal(1000), 0.01), 0.01)
    assert np.max(np.abs(naive[50:-50] - sine(np.arange(0, 10, 0.01))[2][50:-50])) > 2.0  # finite differences fail


def test_csv_derivatives_are_continuous(tmp_path: Path) -> None:
    traj = load_csv_trajectory(sine_csv(tmp_path, dt=0.05, duration=3.0))
    knots = traj.t0 + traj.h * np.arange(1, traj.coef.shape[0])
    eps = 1e-9
    for a, b in zip(traj.evaluate(knots - eps), traj.evaluate(knots + eps), strict=True):
        assert a == pytest.approx(b, abs=1e-6)


def test_csv_extra_columns_any_order_and_hold_outside(tmp_path: Path) -> None:
    traj = load_csv_trajectory(sine_csv(tmp_path, duration=2.0, extra=True))
    assert traj.name == "csv:traj.csv"
    assert (traj.t_start, traj.t_end) == (0.0, pytest.approx(2.0))
    phi_end = traj.evaluate(np.array([2.0]))[0][0]
    phi, dphi, ddphi = traj.evaluate(np.array([-1.0, 2.5, 100.0]))
    assert phi[1] == phi[2] == pytest.approx(phi_end)
    assert phi[0] == pytest.approx(sine(np.array([0.0]))[0][0], abs=1e-5)
    assert list(dphi) == [0.0, 0.0, 0.0] and list(ddphi) == [0.0, 0.0, 0.0]


def test_csv_works_in_the_moment_arm_check(tmp_path: Path) -> None:
    check_trajectory(load_csv_trajectory(sine_csv(tmp_path, duration=3.0)), P, 3.0)
    t = np.arange(0, 3, 0.01)
    path = write_csv(tmp_path, "t,phi\n" + "".join(f"{float(x)},{1.6 * math.sin(x)}\n" for x in t))
    with pytest.raises(TrajectoryError, match="moment arm"):
        check_trajectory(load_csv_trajectory(path), P, 3.0)


GOOD_ROWS = "".join(f"{0.1 * i},{0.01 * i}\n" for i in range(MIN_ROWS))


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "empty file"),
        ("time,angle\n" + GOOD_ROWS, "no column 't'"),
        ("t,angle\n" + GOOD_ROWS, "no column 'phi'"),
        ("t,phi,t\n0,0,0\n", "appears twice"),
        ("t,phi\n" + GOOD_ROWS + "0.9,abc\n", "line 10, column phi: not a number"),
        ("t,phi\n" + GOOD_ROWS + "x,0.1\n", "line 10, column t: not a number"),
        ("t,phi\n" + GOOD_ROWS + "0.9,nan\n", "line 10, column phi: must be finite"),
        ("t,phi\n" + GOOD_ROWS + "inf,0.1\n", "line 10, column t: must be finite"),
        ("t,phi\n" + GOOD_ROWS + "0.7,0.1\n", "line 10, column t: must be strictly increasing"),
        ("t,phi\n" + GOOD_ROWS + "0.7\n", "line 10: 1 fields, the header has 2"),
        ("t,phi\n" + GOOD_ROWS + "0.9,7.0\n", "line 10, column phi: |phi| must be <= 2 pi"),
        ("t,phi\n0,0\n0.1,0.1\n", "2 data rows; a CSV trajectory needs at least"),
    ],
    ids=["empty", "no-t", "no-phi", "dup", "phi-nan-text", "t-text", "nan", "inf", "not-increasing", "short-row",
         "too-large", "too-few"],
)
def test_bad_csv_files_are_refused(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(TrajectoryError) as info:
        load_csv_trajectory(write_csv(tmp_path, text))
    assert needle in str(info.value)
    assert "traj.csv" in str(info.value)


def test_missing_csv_file(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match="cannot read"):
        load_csv_trajectory(tmp_path / "nope.csv")


def test_csv_blank_lines_are_skipped(tmp_path: Path) -> None:
    traj = load_csv_trajectory(write_csv(tmp_path, "t,phi\n\n" + GOOD_ROWS + "\n"))
    assert traj.t_end == pytest.approx(0.1 * (MIN_ROWS - 1))
    # data on a straight line: phi = 0.1 t, so phi' = 0.1 rad/s, phi'' = 0 (cubics are not penalised)
    phi, dphi, ddphi = traj.evaluate(np.linspace(0.0, 0.7, 15))
    assert phi == pytest.approx(0.01 * np.linspace(0.0, 7.0, 15), abs=1e-9)
    assert dphi == pytest.approx(np.full(15, 0.1), abs=1e-9)
    assert ddphi == pytest.approx(np.zeros(15), abs=1e-7)


def test_csv_of_traj_I_drives_the_simulation_like_traj_I(tmp_path: Path) -> None:
    """Traj.I sampled at 10 ms into a CSV, run through the closed loop: the same F_sr and tau_req."""
    from exoassist.control import make_controller
    from exoassist.sim import INDEX, Simulation, SimulationConfig

    t = np.arange(0.0, 3.0 + 1e-9, 0.01)
    phi = traj_I().evaluate(t)[0]
    path = write_csv(tmp_path, "t,phi\n" + "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, phi, strict=True)))
    rows = {}
    for key, traj in (("csv", load_csv_trajectory(path)), ("analytic", traj_I())):
        sim = Simulation(SimulationConfig(P, traj, alpha=0.5), make_controller("pid", {}))
        rows[key] = sim.run(2.5)
    for col, tol in (("phi", 1e-6), ("F_sr", 0.05), ("tau_req", 0.01), ("F_s", 0.05)):
        diff = np.max(np.abs(rows["csv"][:, INDEX[col]] - rows["analytic"][:, INDEX[col]]))
        assert diff < tol, (col, diff)
