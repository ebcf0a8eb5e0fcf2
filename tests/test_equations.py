"""The paper's Eqs. (3)-(17) against hand-worked values and invariants.

Hand-worked geometry with d_1 = 0.30 m, d_2 = 0.15 m (the shipped values):

phi = 0:
  L_s^2 = 0.09 + 0.0225 - 2 (0.30)(0.15)(1) = 0.0225       -> L_s = 0.15 m   (Eq. 8)
  cos psi = (0.09 + 0.0225 - 0.0225) / (2 (0.30)(0.15)) = 0.09 / 0.09 = 1    (Eq. 7)
  moment arm = d_2 cos(0) cos psi = 0.15 m                                   (Eq. 6)
  Delta L_s = 0.15 - sqrt(0.1125) = 0.15 - 0.335410 = -0.185410 m            (Eq. 11)
  Delta L_s' = d_1 d_2 sin(0) phi' / L_s = 0

phi = -pi/3 (cos = 1/2, sin = -sqrt(3)/2):
  L_s^2 = 0.1125 - 0.09 (1/2) = 0.0675                      -> L_s = 0.15 sqrt(3) = 0.259808 m
  cos psi = (0.09 + 0.0675 - 0.0225) / (2 (0.30)(0.15 sqrt 3)) = 0.135 / (0.09 sqrt 3) = sqrt(3)/2
  moment arm = 0.15 (1/2)(sqrt(3)/2) = 0.0375 sqrt(3) = 0.064952 m
  Delta L_s = 0.15 sqrt(3) - sqrt(0.1125) = 0.259808 - 0.335410 = -0.075603 m
  Delta L_s' = 0.045 (-sqrt(3)/2) phi' / (0.15 sqrt 3) = -0.15 phi'
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exoassist.model import default_parameters, outputs_function, param_vector
from exoassist.model import equations as eq
from exoassist.model.params import Parameters

P = default_parameters()
S3 = math.sqrt(3.0)


def test_geometry_at_zero_by_hand() -> None:
    assert eq.actuator_length(P, 0.0) == pytest.approx(0.15, abs=1e-12)
    assert eq.cos_psi(P, 0.0) == pytest.approx(1.0, abs=1e-12)
    assert eq.moment_arm(P, 0.0) == pytest.approx(0.15, abs=1e-12)
    assert eq.length_change(P, 0.0) == pytest.approx(0.15 - math.sqrt(0.1125), abs=1e-12)
    assert eq.length_change(P, 0.0) == pytest.approx(-0.185410, abs=1e-6)
    assert eq.length_change_rate(P, 0.0, 0.7) == pytest.approx(0.0, abs=1e-15)


def test_geometry_at_minus_pi_over_3_by_hand() -> None:
    phi = -math.pi / 3
    assert eq.actuator_length(P, phi) == pytest.approx(0.15 * S3, rel=1e-12)
    assert eq.cos_psi(P, phi) == pytest.approx(S3 / 2, rel=1e-12)
    assert eq.moment_arm(P, phi) == pytest.approx(0.0375 * S3, rel=1e-12)
    assert eq.moment_arm(P, phi) == pytest.approx(0.064952, abs=1e-6)
    assert eq.length_change(P, phi) == pytest.approx(-0.075603, abs=1e-6)
    assert eq.length_change_rate(P, phi, 0.5) == pytest.approx(-0.15 * 0.5, rel=1e-12)


def test_torques_and_forces_by_hand() -> None:
    phi, dphi, ddphi = -math.pi / 3, 0.5, 2.0
    # Eq. (5) rhs: 0.6*2 + 1*0.5 + 6*9.81*0.25*(-sqrt3/2) = 1.7 - 14.715*0.866025 = -11.043564
    tau_req = 1.7 - 14.715 * S3 / 2
    assert eq.required_torque(P, phi, dphi, ddphi) == pytest.approx(tau_req, rel=1e-12)
    assert tau_req == pytest.approx(-11.043564, abs=1e-6)
    # Eq. (13), alpha = 0.5: 0.5 * tau_req / (0.0375 sqrt 3) = -85.0132 N
    assert eq.reference_force(P, 0.5, phi, dphi, ddphi) == pytest.approx(0.5 * tau_req / (0.0375 * S3), rel=1e-12)
    assert eq.reference_force(P, 0.5, phi, dphi, ddphi) == pytest.approx(-85.0132, abs=1e-3)
    # Eq. (10) with y_m = 0.01 m, y_m' = 0.2 m/s:
    # 30000 (0.01 + 0.075603) + 50 (0.2 + 0.075) = 2568.08 + 13.75 = 2581.83 N
    dL = 0.15 * S3 - math.sqrt(0.1125)
    F_s = 30000 * (0.01 - dL) + 50 * (0.2 + 0.075)
    assert eq.spring_force(P, 0.01, 0.2, phi, dphi) == pytest.approx(F_s, rel=1e-12)
    assert F_s == pytest.approx(2581.83, abs=0.01)
    # Eq. (16): 30000*0.01 + 50*0.2 = 310 N; Eq. (17): -30000 dL - 50 (-0.075) = 2271.83 N
    assert eq.nominal_force(P, 0.01, 0.2) == pytest.approx(310.0, rel=1e-12)
    assert eq.disturbance_force(P, phi, dphi) == pytest.approx(-30000 * dL + 3.75, rel=1e-12)
    # Eq. (6): tau_e = F_s * arm
    assert eq.actuator_torque(P, phi, 100.0) == pytest.approx(100.0 * 0.0375 * S3, rel=1e-12)
    # Eq. (12) solved for y_m'': (100 - 800*0.2 - 30 - 50) / 40 = -3.5 m/s^2
    assert eq.motor_acceleration(P, 100.0, 0.2, 50.0, 30.0) == pytest.approx(-3.5, rel=1e-12)
    # tau_h = tau_req - tau_e (Eq. 5 solved for tau_h)
    assert eq.human_torque(P, phi, dphi, ddphi, 100.0) == pytest.approx(tau_req - 100.0 * 0.0375 * S3, rel=1e-12)


def test_outputs_function_matches_hand_values() -> None:
    phi, dphi, ddphi = -math.pi / 3, 0.5, 2.0
    pv = param_vector(P)
    out = [float(v) for v in outputs_function()(phi, dphi, ddphi, 0.01, 0.2, 0.5, pv, pv)]
    F_s, F_sr, tau_req, tau_e, tau_h, F_sd, F_sn = out
    assert F_s == pytest.approx(2581.83, abs=0.01)
    assert F_sr == pytest.approx(-85.0132, abs=1e-3)
    assert tau_req == pytest.approx(-11.043564, abs=1e-6)
    assert tau_e == pytest.approx(F_s * 0.0375 * S3, rel=1e-12)
    assert tau_h == pytest.approx(tau_req - tau_e, rel=1e-12)
    assert F_sn == pytest.approx(310.0, rel=1e-12)
    assert F_sd + F_sn == pytest.approx(F_s, rel=1e-12)


def test_smooth_sign() -> None:
    assert eq.smooth_sign(0.0, 0.01) == 0.0
    assert eq.smooth_sign(1.0, 0.01) == pytest.approx(1.0, abs=1e-12)
    assert eq.smooth_sign(-1.0, 0.01) == pytest.approx(-1.0, abs=1e-12)
    assert eq.smooth_sign(0.01, 0.01) == pytest.approx(math.tanh(1.0))


# ---------------------------------------------------------------- invariants (hypothesis)

finite = dict(allow_nan=False, allow_infinity=False)
phis = st.floats(-1.45, 1.45, **finite)  # |phi| < pi/2: the moment arm stays away from 0
rates = st.floats(-10.0, 10.0, **finite)


@st.composite
def parameter_sets(draw: st.DrawFn) -> Parameters:
    """Physically valid parameter sets around the shipped ones (d_1 > d_2 as in the design)."""
    scale = lambda lo, hi: draw(st.floats(lo, hi, **finite))  # noqa: E731
    d_1 = 0.30 * scale(0.5, 2.0)
    d_2 = d_1 * scale(0.2, 0.8)
    return dataclasses.replace(
        P, I_p=0.6 * scale(0.2, 5), B_p=scale(0.0, 5.0), m_p=6.0 * scale(0.2, 5), L_gp=0.25 * scale(0.3, 3),
        d_1=d_1, d_2=d_2, K_s=30000 * scale(0.1, 10), B_s=scale(0.0, 500.0), M_m=40 * scale(0.1, 5),
    )


@settings(max_examples=60, deadline=None)
@given(parameter_sets(), phis, rates, st.floats(-1.0, 1.0, **finite), st.floats(-5.0, 5.0, **finite))
def test_eqs_15_to_17_sum_to_eq_10(p: Parameters, phi: float, dphi: float, y_m: float, dy_m: float) -> None:
    F_s = eq.spring_force(p, y_m, dy_m, phi, dphi)
    parts = eq.nominal_force(p, y_m, dy_m) + eq.disturbance_force(p, phi, dphi)
    assert parts == pytest.approx(F_s, rel=1e-9, abs=1e-9 * (p.K_s + p.B_s))


@settings(max_examples=60, deadline=None)
@given(parameter_sets(), phis, rates, rates, st.floats(0.0, 1.0, **finite))
def test_ideal_force_controller_gives_eq_14(p: Parameters, phi: float, dphi: float, ddphi: float,
                                           alpha: float) -> None:
    """F_s = F_sr with p_est = p_true: tau_h = (1 - alpha) tau_req (Eq. 14); alpha = 1 gives 0."""
    tau_req = eq.required_torque(p, phi, dphi, ddphi)
    F_sr = eq.reference_force(p, alpha, phi, dphi, ddphi)
    tau_h = eq.human_torque(p, phi, dphi, ddphi, F_sr)
    tol = 1e-9 * (abs(tau_req) + p.m_p * p.g * p.L_gp + 1.0)
    assert tau_h == pytest.approx((1 - alpha) * tau_req, abs=tol)
    assert eq.human_torque(p, phi, dphi, ddphi, eq.reference_force(p, 1.0, phi, dphi, ddphi)) == pytest.approx(0.0, abs=tol)


@settings(max_examples=40, deadline=None)
@given(parameter_sets(), phis, rates, rates, st.floats(0.0, 1.0, **finite))
def test_ideal_force_through_the_simulators_output_function(p: Parameters, phi: float, dphi: float, ddphi: float,
                                                            alpha: float) -> None:
    """The same through outputs_function: a spring state with F_s = F_sr gives tau_h = (1 - alpha) tau_req."""
    pv = param_vector(p)
    F_sr = eq.reference_force(p, alpha, phi, dphi, ddphi)
    y_m = eq.length_change(p, phi) + F_sr / p.K_s  # spring deflected by exactly F_sr / K_s
    dy_m = eq.length_change_rate(p, phi, dphi)
    F_s, F_sr2, tau_req, _, tau_h, _, _ = (float(v) for v in outputs_function()(phi, dphi, ddphi, y_m, dy_m, alpha, pv, pv))
    assert F_s == pytest.approx(F_sr, rel=1e-7, abs=1e-6)
    assert F_sr2 == pytest.approx(F_sr, rel=1e-12, abs=1e-12)
    assert tau_h == pytest.approx((1 - alpha) * tau_req, abs=1e-6 * (abs(tau_req) + 1.0))


mismatch = st.floats(-0.5, 0.5, **finite)


@settings(max_examples=60, deadline=None)
@given(phis, rates, rates, st.floats(0.0, 1.0, **finite), mismatch, mismatch, mismatch, mismatch)
def test_eq_3_with_model_mismatch(phi: float, dphi: float, ddphi: float, alpha: float,
                                  e_I: float, e_B: float, e_m: float, e_L: float) -> None:
    """Ideal force control on estimated dynamics: tau_h = (M - a M^) phi'' + (C - a C^) phi' + (G - a G^)."""
    p_est = P.with_mismatch({"I_p": e_I, "B_p": e_B, "m_p": e_m, "L_gp": e_L})
    F_sr = eq.reference_force(p_est, alpha, phi, dphi, ddphi)
    tau_h = eq.human_torque(P, phi, dphi, ddphi, F_sr)
    I_h, B_h = 0.6 * (1 + e_I), 1.0 * (1 + e_B)
    G_h = 6.0 * (1 + e_m) * 9.81 * 0.25 * (1 + e_L) * math.sin(phi)
    expected = (0.6 - alpha * I_h) * ddphi + (1.0 - alpha * B_h) * dphi + (6 * 9.81 * 0.25 * math.sin(phi) - alpha * G_h)
    assert tau_h == pytest.approx(expected, abs=1e-9 * (abs(expected) + 20.0))


def test_mismatch_scales_estimates_and_refuses_bad_keys() -> None:
    p_est = P.with_mismatch({"K_s": 0.1, "I_p": -0.2})
    assert p_est.K_s == pytest.approx(33000.0)
    assert p_est.I_p == pytest.approx(0.48)
    assert p_est.m_p == P.m_p
    from exoassist.model import ParameterError

    with pytest.raises(ParameterError, match="F_m_max"):
        P.with_mismatch({"F_m_max": 0.1})
    with pytest.raises(ParameterError, match="I_p"):
        P.with_mismatch({"I_p": float("nan")})


def test_evaluate_geometry_vectorised_matches_scalar() -> None:
    from exoassist.model import evaluate_geometry

    phi = np.array([0.0, -math.pi / 3, 0.4])
    geo = evaluate_geometry(phi, P)
    assert geo["L_s"] == pytest.approx([0.15, 0.15 * S3, float(eq.actuator_length(P, 0.4))], rel=1e-12)
    assert geo["arm"] == pytest.approx([0.15, 0.0375 * S3, float(eq.moment_arm(P, 0.4))], rel=1e-12)
