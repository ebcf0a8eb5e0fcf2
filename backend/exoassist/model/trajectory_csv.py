"""A prescribed arm trajectory read from a CSV file of samples (t [s], phi [rad]).

File format: a header row naming the columns, which must include ``t`` and ``phi`` (other
columns, e.g. those of an ``exoassist simulate`` output, are ignored); then one sample per
row.  ``t`` must be strictly increasing, every value finite, at least :data:`MIN_ROWS` rows,
|phi| <= 2 pi.  Any breach raises :class:`TrajectoryError` naming the line and column.

Smooth differentiation: phi(t) is fitted by a **quintic P-spline** (Eilers & Marx): a
least-squares fit with uniform knots (spacing h = ``knot_spacing`` [s], default
:data:`KNOTS_PER_SAMPLE` x the median sample interval) plus a fourth-order difference penalty
on the B-spline coefficients.  The penalty keeps the fit well posed across gaps in the data,
does not bias polynomials up to degree 3, and makes the fit a low-pass filter: its relative
weight is (1 / (cutoff h))^8, which puts the filter's -3 dB point near ``cutoff`` [rad/s]
(default :data:`DEFAULT_CUTOFF`; measured: gain 0.7 at the cutoff, 0.998 at half of it, < 0.01
at twice it, for 2 ms and 10 ms sampling).  Noise on phi is what makes the second derivative
hard: lower the cutoff for noisy measurements.  The fitted spline is C^4, so phi, phi' and
phi'' are continuous; they are evaluated analytically (piecewise-polynomial form, Horner).
Accuracy (measured, 10 ms samples of (pi/6) sin(3t + 0.3), default settings): phi' within
1e-3 rad/s and phi'' within 6e-2 rad/s^2 everywhere, 100x better away from the ends.

Outside the data range the trajectory **holds**: phi stays at the fit's value at the first
(last) sample and phi' = phi'' = 0 (the arm rests there).  :attr:`CsvTrajectory.t_start`
and :attr:`CsvTrajectory.t_end` give the range so callers can limit a run to it.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .trajectory import TrajectoryError

FloatArray = NDArray[np.float64]

#: Fewest samples a CSV trajectory may have.
MIN_ROWS = 8
#: Most samples a CSV trajectory may have.
MAX_ROWS = 200_000
#: Largest |phi| [rad] accepted.
MAX_ABS_PHI = 2 * math.pi
#: Default knot spacing in units of the median sample interval.
KNOTS_PER_SAMPLE = 3.0
#: Default cutoff [rad/s] of the fit's low-pass (about 6 Hz; human joint motion is slower).
DEFAULT_CUTOFF = 40.0
#: Spline degree (quintic).
DEGREE = 5
#: Difference operator of the P-spline penalty (order 4: cubics are not penalised).
PENALTY_DIFF = (1.0, -4.0, 6.0, -4.0, 1.0)


def _uniform_basis_matrix(p: int = DEGREE) -> FloatArray:
    """M[j, q]: coefficient of u^q in the j-th uniform B-spline of degree p active on a knot interval.

    On interval m with local coordinate u in [0, 1), the active basis functions are
    N_{m+j}(u) = B((u + p - j)), j = 0..p, where B is the cardinal B-spline of degree p
    B(s) = 1/p! sum_k (-1)^k C(p+1, k) (s - k)_+^p.
    """
    M = np.zeros((p + 1, p + 1))
    for j in range(p + 1):
        poly = np.polynomial.Polynomial([0.0])
        for k in range(p - j + 1):  # (s - k)_+ > 0 for these k when u in [0, 1)
            shift = p - j - k
            poly = poly + (-1) ** k * math.comb(p + 1, k) * np.polynomial.Polynomial([shift, 1.0]) ** p
        coef = np.asarray(poly.coef, dtype=float) / math.factorial(p)
        M[j, : coef.size] = coef
    return M


_BASIS = _uniform_basis_matrix()


@dataclass(frozen=True)
class CsvTrajectory:
    """phi(t) as a piecewise quintic on uniform intervals [t0 + m h, t0 + (m + 1) h), m = 0..K-1.

    ``coef[m, q]`` multiplies u^q with u = (t - t0)/h - m.  Angles in rad, times in s.
    """

    name: str
    t0: float
    h: float
    coef: FloatArray
    t_start: float
    t_end: float

    def evaluate(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(phi [rad], phi' [rad/s], phi'' [rad/s^2]) at times ``t`` [s]; holds outside [t_start, t_end]."""
        tt = np.asarray(t, dtype=float)
        inside = (tt >= self.t_start) & (tt <= self.t_end)
        tc = np.clip(tt, self.t_start, self.t_end)
        x = (tc - self.t0) / self.h
        K = self.coef.shape[0]
        m = np.clip(np.floor(x).astype(np.int64), 0, K - 1)
        u = x - m
        a = self.coef[m]  # (..., 6)
        phi = a[..., 5]
        d1 = 5.0 * a[..., 5]
        d2 = 20.0 * a[..., 5]
        for q in (4, 3, 2):
            phi = phi * u + a[..., q]
            d1 = d1 * u + q * a[..., q]
            d2 = d2 * u + q * (q - 1) * a[..., q]
        phi = phi * u + a[..., 1]
        d1 = d1 * u + a[..., 1]
        phi = phi * u + a[..., 0]
        dphi = np.where(inside, d1 / self.h, 0.0)
        ddphi = np.where(inside, d2 / self.h**2, 0.0)
        return np.asarray(phi, dtype=float), np.asarray(dphi, dtype=float), np.asarray(ddphi, dtype=float)


def fit_pspline(t: FloatArray, phi: FloatArray, name: str, knot_spacing: float | None = None,
                cutoff: float = DEFAULT_CUTOFF) -> CsvTrajectory:
    """Fit the quintic P-spline described in the module docstring to samples (t [s], phi [rad])."""
    t = np.asarray(t, dtype=float)
    phi = np.asarray(phi, dtype=float)
    span = float(t[-1] - t[0])
    if knot_spacing is None:
        knot_spacing = KNOTS_PER_SAMPLE * float(np.median(np.diff(t)))
    if not (math.isfinite(knot_spacing) and knot_spacing > 0):
        raise TrajectoryError(f"knot spacing must be a positive number of seconds, got {knot_spacing}")
    if not (cutoff > 0):  # also refuses NaN; +inf means no penalty
        raise TrajectoryError(f"cutoff must be a positive number of rad/s, got {cutoff}")
    K = max(1, math.ceil(span / knot_spacing - 1e-9))
    h = span / K
    smoothing = (1.0 / (cutoff * h)) ** 8
    n = K + DEGREE  # number of B-spline coefficients
    x = (t - t[0]) / h
    m = np.clip(np.floor(x).astype(np.int64), 0, K - 1)
    u = x - m
    U = np.vander(u, DEGREE + 1, increasing=True)  # (N, 6): u^q
    vals = U @ _BASIS.T  # (N, 6): basis j at each sample

    # Banded normal matrix: band[i, d] = A[i + d, i], d = 0..DEGREE (lower band, symmetric).
    band = np.zeros((n, DEGREE + 1))
    for j in range(DEGREE + 1):
        for d in range(DEGREE + 1 - j):
            band[:, d] += np.bincount(m + j, weights=vals[:, j] * vals[:, j + d], minlength=n)
    rhs = np.zeros(n)
    for j in range(DEGREE + 1):
        rhs += np.bincount(m + j, weights=vals[:, j] * phi, minlength=n)
    if smoothing > 0 and n >= len(PENALTY_DIFF):
        mu = smoothing * float(np.mean(band[:, 0]))
        D = np.array(PENALTY_DIFF)
        nr = n - len(D) + 1  # rows of the difference matrix
        for a in range(len(D)):
            for b in range(a, len(D)):
                band[a : a + nr, b - a] += mu * D[a] * D[b]
    rows, cols, data = [], [], []
    for d in range(DEGREE + 1):
        idx = np.arange(n - d)
        v = band[: n - d, d]
        rows += [idx + d, idx] if d else [idx]
        cols += [idx, idx + d] if d else [idx]
        data += [v, v] if d else [v]
    A = ca.DM.triplet(np.concatenate(rows).tolist(), np.concatenate(cols).tolist(), ca.DM(np.concatenate(data)), n, n)
    c = np.asarray(ca.solve(A, ca.DM(rhs), "csparse")).ravel()
    if not np.all(np.isfinite(c)):
        raise TrajectoryError(f"{name}: the spline fit failed (non-finite coefficients)")
    windows = np.lib.stride_tricks.sliding_window_view(c, DEGREE + 1)[:K]  # (K, 6)
    coef = windows @ _BASIS
    return CsvTrajectory(name=name, t0=float(t[0]), h=h, coef=np.ascontiguousarray(coef),
                         t_start=float(t[0]), t_end=float(t[-1]))


def read_csv_samples(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """Read and validate the (t, phi) columns of a CSV file; raise TrajectoryError naming line and column."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryError(f"{p}: cannot read the trajectory CSV: {exc}") from exc
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None or not any(h.strip() for h in header):
        raise TrajectoryError(f"{p}: empty file; expected a header row with columns t,phi")
    names = [h.strip() for h in header]
    for col in ("t", "phi"):
        if col not in names:
            raise TrajectoryError(f"{p}: line 1: header has no column {col!r} (got {','.join(names)}); "
                                  "expected a header row with columns t,phi")
        if names.count(col) > 1:
            raise TrajectoryError(f"{p}: line 1: column {col!r} appears twice in the header")
    it, ip = names.index("t"), names.index("phi")
    ts: list[float] = []
    phis: list[float] = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not f.strip() for f in row):
            continue  # blank line
        if len(row) != len(names):
            raise TrajectoryError(f"{p}: line {lineno}: {len(row)} fields, the header has {len(names)}")
        vals = []
        for col, i in (("t", it), ("phi", ip)):
            raw = row[i].strip()
            try:
                v = float(raw)
            except ValueError:
                raise TrajectoryError(f"{p}: line {lineno}, column {col}: not a number: {raw!r}") from None
            if not math.isfinite(v):
                raise TrajectoryError(f"{p}: line {lineno}, column {col}: must be finite, got {raw!r}")
            vals.append(v)
        tv, pv = vals
        if abs(pv) > MAX_ABS_PHI:
            raise TrajectoryError(f"{p}: line {lineno}, column phi: |phi| must be <= 2 pi rad, got {pv:g}")
        if ts and tv <= ts[-1]:
            raise TrajectoryError(f"{p}: line {lineno}, column t: must be strictly increasing, "
                                  f"got {tv:g} after {ts[-1]:g}")
        ts.append(tv)
        phis.append(pv)
        if len(ts) > MAX_ROWS:
            raise TrajectoryError(f"{p}: more than {MAX_ROWS} rows")
    if len(ts) < MIN_ROWS:
        raise TrajectoryError(f"{p}: {len(ts)} data rows; a CSV trajectory needs at least {MIN_ROWS}")
    return np.asarray(ts), np.asarray(phis)


def load_csv_trajectory(path: str | Path, knot_spacing: float | None = None,
                        cutoff: float = DEFAULT_CUTOFF) -> CsvTrajectory:
    """A :class:`~exoassist.model.trajectory.Trajectory` from a (t, phi) CSV file, differentiated smoothly.

    ``knot_spacing`` [s] (default 3 median sample intervals) and ``cutoff`` [rad/s] (the fit's
    low-pass, default 40 rad/s) set the P-spline fit; see the module docstring.
    """
    t, phi = read_csv_samples(path)
    return fit_pspline(t, phi, name=f"csv:{Path(path).name}", knot_spacing=knot_spacing, cutoff=cutoff)
