"""Figures of merit of one closed-loop run (rows of :data:`~exoassist.sim.columns.COLUMNS`).

Every integral over time uses the rectangle rule that matches the zero-order hold of the
simulation: row k stands for the interval [t_k, t_k + T) of one control period T, so a run
of n rows covers n T seconds and ``ISE = sum_k e_k^2 T`` (Eq. 24 with e = F_sr - F_s).

``saturated_fraction`` is the fraction of rows whose F_m lies at a force limit within
:data:`SATURATION_TOLERANCE` (relative to the limit span): ``F_m <= F_m_min + tol`` or
``F_m >= F_m_max - tol`` with ``tol = SATURATION_TOLERANCE * (F_m_max - F_m_min)``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .columns import INDEX

FloatArray = NDArray[np.float64]

#: Tolerance of the saturation test, as a fraction of F_m_max - F_m_min (1e-4 of 3000 N = 0.3 N).
SATURATION_TOLERANCE = 1e-4

#: Column names of ``metrics.csv`` after the run's labels (controller, trajectory, alpha).
METRIC_NAMES: tuple[str, ...] = (
    "ise", "rms_error", "max_abs_error", "max_abs_F_m", "saturated_fraction", "rms_tau_h",
)


def _vector(x: ArrayLike, name: str) -> FloatArray:
    v = np.asarray(x, dtype=float).ravel()
    if v.size == 0:
        raise ValueError(f"{name}: needs at least one sample")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: contains a non-finite value")
    return v


def _period(dt: float) -> float:
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"sample period must be a positive finite number of seconds, got {dt!r}")
    return float(dt)


def ise(error: ArrayLike, dt: float) -> float:
    """Eq. (24): integral of e(t)^2 dt [N^2 s], rectangle rule over samples ``dt`` [s] apart."""
    e = _vector(error, "error")
    return float(np.sum(e * e) * _period(dt))


def rms(x: ArrayLike) -> float:
    """Root mean square of the samples (same unit as x)."""
    v = _vector(x, "signal")
    return float(math.sqrt(np.mean(v * v)))


def max_abs(x: ArrayLike) -> float:
    """Largest magnitude of the samples (same unit as x)."""
    return float(np.max(np.abs(_vector(x, "signal"))))


def saturated_fraction(F_m: ArrayLike, F_m_min: float, F_m_max: float, rel_tol: float = SATURATION_TOLERANCE) -> float:
    """Fraction in [0, 1] of samples with F_m [N] within ``rel_tol * (F_m_max - F_m_min)`` of a limit."""
    f = _vector(F_m, "F_m")
    if not (math.isfinite(F_m_min) and math.isfinite(F_m_max)) or F_m_min >= F_m_max:
        raise ValueError(f"force limits must be finite with F_m_min < F_m_max, got [{F_m_min}, {F_m_max}]")
    tol = rel_tol * (F_m_max - F_m_min)
    at_bound = (f <= F_m_min + tol) | (f >= F_m_max - tol)
    return float(np.count_nonzero(at_bound) / f.size)


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one run: ise [N^2 s], rms/max errors [N], max |F_m| [N], saturated fraction,
    rms tau_h [N m]; ``rms_F_m`` [N] (control effort) is reported but not a metrics.csv column."""

    ise: float
    rms_error: float
    max_abs_error: float
    max_abs_F_m: float
    saturated_fraction: float
    rms_tau_h: float
    rms_F_m: float

    def csv_values(self) -> dict[str, float]:
        """The metrics.csv columns (:data:`METRIC_NAMES`)."""
        d = asdict(self)
        return {k: d[k] for k in METRIC_NAMES}


def compute_metrics(rows: ArrayLike, dt: float, F_m_min: float, F_m_max: float) -> RunMetrics:
    """All metrics of an (n, len(COLUMNS)) array of rows sampled every ``dt`` [s]."""
    r = np.asarray(rows, dtype=float)
    if r.ndim != 2 or r.shape[1] != len(INDEX):
        raise ValueError(f"rows must have shape (n, {len(INDEX)}), got {r.shape}")
    e = r[:, INDEX["error"]]
    F_m = r[:, INDEX["F_m"]]
    return RunMetrics(
        ise=ise(e, dt),
        rms_error=rms(e),
        max_abs_error=max_abs(e),
        max_abs_F_m=max_abs(F_m),
        saturated_fraction=saturated_fraction(F_m, F_m_min, F_m_max),
        rms_tau_h=rms(r[:, INDEX["tau_h"]]),
        rms_F_m=rms(F_m),
    )
