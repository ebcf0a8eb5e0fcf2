"""Prescribed arm trajectories phi(t) with analytic first and second derivatives.

The FUM-Physio servo enforces the arm motion, so a trajectory is an input of the
simulation, not a state.  Angles in rad, time in s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class TrajectoryError(ValueError):
    """A trajectory that cannot be used (bad definition, or an angle the model cannot take)."""


class Trajectory(Protocol):
    """Anything that gives phi, phi', phi'' at given times."""

    @property
    def name(self) -> str:
        """A short label (``"I"``, ``"II"``, ``"III"``, ``"harmonics"``, a file name)."""
        ...

    def evaluate(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return (phi [rad], phi' [rad/s], phi'' [rad/s^2]) at times ``t`` [s]."""
        ...


@dataclass(frozen=True)
class Harmonic:
    """One term A sin(omega t + phase): amplitude [rad], omega [rad/s], phase [rad]."""

    amplitude: float
    omega: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        for key in ("amplitude", "omega", "phase"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise TrajectoryError(f"harmonic {key} must be a finite number, got {v!r}")
        if abs(self.amplitude) > 2 * math.pi:
            raise TrajectoryError(f"harmonic amplitude must be at most 2 pi rad, got {self.amplitude}")
        if not 0.0 <= self.omega <= 100.0:
            raise TrajectoryError(f"harmonic omega must lie in [0, 100] rad/s, got {self.omega}")


@dataclass(frozen=True)
class HarmonicTrajectory:
    """phi(t) = offset + sum_i A_i sin(omega_i t + phase_i)."""

    name: str
    offset: float
    harmonics: tuple[Harmonic, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not math.isfinite(self.offset) or abs(self.offset) > 2 * math.pi:
            raise TrajectoryError(f"trajectory offset must be finite and at most 2 pi rad, got {self.offset}")
        if len(self.harmonics) > 64:
            raise TrajectoryError(f"at most 64 harmonics, got {len(self.harmonics)}")

    def evaluate(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        tt = np.asarray(t, dtype=float)
        phi = np.full_like(tt, self.offset)
        dphi = np.zeros_like(tt)
        ddphi = np.zeros_like(tt)
        for h in self.harmonics:
            arg = h.omega * tt + h.phase
            s, c = np.sin(arg), np.cos(arg)
            phi += h.amplitude * s
            dphi += h.amplitude * h.omega * c
            ddphi -= h.amplitude * h.omega**2 * s
        return phi, dphi, ddphi


def traj_I(omega: float = 1.0) -> HarmonicTrajectory:
    """Traj.I, Eq. (25): phi = pi/6 (sin(omega t + pi/2) - 1); the paper's omega is 1 rad/s."""
    return HarmonicTrajectory("I", -math.pi / 6, (Harmonic(math.pi / 6, omega, math.pi / 2),))


def traj_II() -> HarmonicTrajectory:
    """Traj.II, Eq. (26): -3/50 (cos(3pi/20 + 3t) + cos(pi/40 + t/3) + sin(11pi/40 + t/2)
    + sin(2pi/5 + 2t) + sin(3pi/20 + t)); cos(x) is written sin(x + pi/2)."""
    a = -3.0 / 50.0
    terms = (
        Harmonic(a, 3.0, 3 * math.pi / 20 + math.pi / 2),
        Harmonic(a, 1.0 / 3.0, math.pi / 40 + math.pi / 2),
        Harmonic(a, 0.5, 11 * math.pi / 40),
        Harmonic(a, 2.0, 2 * math.pi / 5),
        Harmonic(a, 1.0, 3 * math.pi / 20),
    )
    return HarmonicTrajectory("II", 0.0, terms)


def traj_III() -> HarmonicTrajectory:
    """Traj.III: Traj.I at omega = 3 rad/s (Sec. V)."""
    return HarmonicTrajectory("III", -math.pi / 6, (Harmonic(math.pi / 6, 3.0, math.pi / 2),))


def harmonic_sum(terms: Sequence[tuple[float, float, float]], offset: float = 0.0) -> HarmonicTrajectory:
    """A user trajectory: ``offset + sum A sin(omega t + phase)`` from (A, omega, phase) triples."""
    if not terms:
        raise TrajectoryError("a harmonic trajectory needs at least one (amplitude, omega, phase) term")
    return HarmonicTrajectory("harmonics", float(offset), tuple(Harmonic(*map(float, t)) for t in terms))


#: Names accepted on the command line and over the API.
BUILTIN_TRAJECTORIES = ("I", "II", "III")


def builtin_trajectory(name: str, omega: float | None = None) -> HarmonicTrajectory:
    """Traj.I (``omega`` selectable, default 1 rad/s), Traj.II, or Traj.III by name."""
    if name == "I":
        w = 1.0 if omega is None else omega
        if isinstance(w, bool) or not math.isfinite(w) or not 0.0 < w <= 20.0:
            raise TrajectoryError(f"omega must lie in (0, 20] rad/s, got {w}")
        return traj_I(w)
    if name == "II":
        return traj_II()
    if name == "III":
        return traj_III()
    raise TrajectoryError(f"unknown trajectory {name!r}; choose one of {', '.join(BUILTIN_TRAJECTORIES)}")
