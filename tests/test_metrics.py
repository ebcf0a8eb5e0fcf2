"""Metrics against hand-worked values and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exoassist.sim.columns import COLUMNS, INDEX
from exoassist.sim.metrics import (
    SATURATION_TOLERANCE,
    compute_metrics,
    ise,
    max_abs,
    rms,
    saturated_fraction,
)


def test_ise_of_a_constant_error_is_c_squared_times_duration() -> None:
    # e = 2 N for 100 samples of 5 ms: 4 N^2 * 0.5 s = 2 N^2 s
    assert ise(np.full(100, 2.0), 0.005) == pytest.approx(2.0, rel=1e-12)


def test_ise_of_a_sine_over_one_period_is_pi() -> None:
    # integral_0^{2 pi} sin^2 t dt = pi; the rectangle rule is exact for whole periods (n >= 3)
    for n in (3, 7, 64, 1000):
        t = np.arange(n) * (2 * math.pi / n)
        assert ise(np.sin(t), 2 * math.pi / n) == pytest.approx(math.pi, rel=1e-12)


def test_ise_of_a_scaled_sine_with_amplitude_a() -> None:
    # e = 3 sin(2 t) over [0, pi): 9 * pi / 2
    n = 400
    dt = math.pi / n
    t = np.arange(n) * dt
    assert ise(3 * np.sin(2 * t), dt) == pytest.approx(9 * math.pi / 2, rel=1e-12)


def test_rms_and_max_abs_by_hand() -> None:
    assert rms([3.0, 4.0]) == pytest.approx(math.sqrt(12.5))
    assert rms([-2.0, -2.0, -2.0]) == pytest.approx(2.0)
    assert max_abs([-5.0, 2.0, 4.9]) == 5.0


def test_saturated_fraction_counts_samples_within_the_tolerance_of_a_limit() -> None:
    tol = SATURATION_TOLERANCE * 3000.0  # 0.3 N
    assert tol == pytest.approx(0.3)
    F = [-1500.0, -1499.8, 0.0, 1499.5, 1500.0]  # bound, within 0.2 N, free, 0.5 N away, bound
    assert saturated_fraction(F, -1500.0, 1500.0) == pytest.approx(3 / 5)
    assert saturated_fraction([0.0, 10.0], -1500.0, 1500.0) == 0.0
    assert saturated_fraction([1500.0] * 4, -1500.0, 1500.0) == 1.0


@pytest.mark.parametrize("bad", [[], [1.0, math.nan], [math.inf]])
def test_non_finite_or_empty_signals_are_refused(bad: list[float]) -> None:
    with pytest.raises(ValueError):
        ise(bad, 0.005)
    with pytest.raises(ValueError):
        rms(bad)


@pytest.mark.parametrize("dt", [0.0, -0.005, math.nan, math.inf])
def test_bad_sample_period_is_refused(dt: float) -> None:
    with pytest.raises(ValueError, match="sample period"):
        ise([1.0], dt)


def test_bad_limits_are_refused() -> None:
    with pytest.raises(ValueError, match="F_m_min < F_m_max"):
        saturated_fraction([0.0], 10.0, -10.0)


def test_compute_metrics_reads_the_right_columns() -> None:
    n = 10
    rows = np.zeros((n, len(COLUMNS)))
    rows[:, INDEX["error"]] = 1.0
    rows[:, INDEX["F_m"]] = np.linspace(-1500, 0, n)
    rows[:, INDEX["tau_h"]] = -3.0
    m = compute_metrics(rows, 0.01, -1500.0, 1500.0)
    assert m.ise == pytest.approx(0.1)          # 1 N^2 * 10 * 0.01 s
    assert m.rms_error == pytest.approx(1.0)
    assert m.max_abs_error == pytest.approx(1.0)
    assert m.max_abs_F_m == pytest.approx(1500.0)
    assert m.saturated_fraction == pytest.approx(0.1)  # only the first sample is at a bound
    assert m.rms_tau_h == pytest.approx(3.0)
    assert list(m.csv_values()) == ["ise", "rms_error", "max_abs_error", "max_abs_F_m", "saturated_fraction",
                                    "rms_tau_h"]


def test_compute_metrics_refuses_a_wrong_shape() -> None:
    with pytest.raises(ValueError, match="shape"):
        compute_metrics(np.zeros((3, 5)), 0.005, -1.0, 1.0)


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=1, max_size=50), st.floats(1e-4, 1.0), st.floats(-10, 10))
def test_ise_is_rms_squared_times_duration_and_scales_quadratically(e: list[float], dt: float, k: float) -> None:
    v = ise(e, dt)
    assert v >= 0
    assert v == pytest.approx(rms(e) ** 2 * len(e) * dt, rel=1e-9, abs=1e-12)
    assert ise([k * x for x in e], dt) == pytest.approx(k * k * v, rel=1e-9, abs=1e-9)
