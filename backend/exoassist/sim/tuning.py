"""ISE tuning of a controller's tunable Config fields by running closed-loop simulations.

Cost: ISE, Eq. (24), of one run (:mod:`exoassist.sim.metrics`).  A candidate whose run
diverges, or whose config the controller refuses, costs +inf.

Method (derivative-free, bounded, parallel, deterministic for a given seed):

1. Every tunable field is mapped to u in [0, 1]: linearly, or logarithmically when its
   metadata says ``log`` (u = log(v/lo) / log(hi/lo)); integer fields are rounded.
2. The start point (the controller's defaults unless given) is evaluated.
3. Global phase: a Latin hypercube of ~40 % of the budget over [0, 1]^d.
4. Local phase: a parallel compass (generalized pattern) search from the best point: poll
   u +- s e_i for every field i as one parallel batch; move to the best poll point if it
   lowers the ISE, otherwise halve s (start s = 0.25, stop below 1e-3 or at the budget).

The budget is the number of simulations run; repeated (identical after rounding) candidates
are looked up, not re-run.  Batches run in a process pool (``workers`` processes).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..control.base import ControllerError, controller_class
from ..model.trajectory import TrajectoryError
from .columns import INDEX
from .metrics import ise
from .runner import RunSpec, run
from .simulation import SimulationError

#: Fraction of the budget spent on the Latin hypercube.
GLOBAL_FRACTION = 0.4
#: Initial and final compass step in u.
STEP_START = 0.25
STEP_MIN = 1e-3

Progress = Callable[[int, int, float], None]
#: Cost of one candidate run (picklable: a module-level function); +inf for a failure.
Objective = Callable[[RunSpec], float]


class TuningRunError(ValueError):
    """The tuning problem itself is unusable (no tunable fields, bad budget, failing start run)."""


@dataclass(frozen=True)
class Axis:
    """One tunable field and its map to u in [0, 1]."""

    name: str
    lo: float
    hi: float
    log: bool
    integer: bool

    def decode(self, u: float) -> float | int:
        u = min(max(float(u), 0.0), 1.0)
        v = self.lo * (self.hi / self.lo) ** u if self.log else self.lo + u * (self.hi - self.lo)
        v = min(max(v, self.lo), self.hi)
        return round(v) if self.integer else float(v)

    def encode(self, v: float) -> float:
        if self.hi == self.lo:
            return 0.0
        u = math.log(v / self.lo) / math.log(self.hi / self.lo) if self.log else (v - self.lo) / (self.hi - self.lo)
        return min(max(u, 0.0), 1.0)


def axes_for(controller: str) -> list[Axis]:
    """The tunable fields of ``controller``'s Config as axes."""
    out = []
    for f in controller_class(controller).Config.tunable():
        m = f.metadata
        lo, hi = float(m["lo"]), float(m["hi"])
        out.append(Axis(f.name, lo, hi, bool(m.get("log")) and lo > 0, bool(m.get("integer"))))
    return out


@dataclass
class TuneResult:
    """Best config (all fields), its ISE [N^2 s], the start's ISE and what was run."""

    controller: str
    best_config: dict[str, Any]
    best_ise: float
    start_config: dict[str, Any]
    start_ise: float
    n_runs: int
    n_failed: int
    history: list[tuple[dict[str, Any], float]] = field(default_factory=list)


def evaluate(spec: RunSpec) -> float:
    """ISE [N^2 s] of one run; +inf if the config is refused or the run diverges."""
    try:
        rows = run(spec)
    except TrajectoryError:
        raise
    except (ControllerError, SimulationError, FloatingPointError, ValueError):
        # ValueError also covers a Config's own cross-field checks
        return math.inf
    return ise(rows[:, INDEX["error"]], spec.control_period)


def latin_hypercube(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """n points in [0, 1]^d, one in each of n equal slices of every axis."""
    u = (rng.random((n, d)) + np.arange(n)[:, None]) / n
    for j in range(d):
        u[:, j] = u[rng.permutation(n), j]
    return u


def _pool(workers: int) -> Executor | None:
    if workers <= 1:
        return None
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() and sys.platform != "darwin" else "spawn"
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method))


def default_workers() -> int:
    """Cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class _Tuner:
    def __init__(self, base: RunSpec, axes: Sequence[Axis], start: dict[str, Any], budget: int,
                 pool: Executor | None, progress: Progress | None, objective: Objective) -> None:
        self.base, self.axes, self.start, self.budget = base, list(axes), start, budget
        self.objective = objective
        self.pool, self.progress = pool, progress
        self.cache: dict[tuple[Any, ...], float] = {}
        self.history: list[tuple[dict[str, Any], float]] = []
        self.n_runs = 0
        self.n_failed = 0
        self.best_u: np.ndarray | None = None
        self.best = math.inf

    def config(self, u: np.ndarray) -> dict[str, Any]:
        c = dict(self.start)
        for a, ui in zip(self.axes, u, strict=True):
            c[a.name] = a.decode(ui)
        return c

    def key(self, u: np.ndarray) -> tuple[Any, ...]:
        return tuple(a.decode(ui) for a, ui in zip(self.axes, u, strict=True))

    @property
    def left(self) -> int:
        return self.budget - self.n_runs

    def batch(self, points: Sequence[np.ndarray]) -> list[float]:
        """ISE of each point (cached ones looked up; new ones run, at most the budget left)."""
        new: dict[tuple[Any, ...], np.ndarray] = {}
        for u in points:
            k = self.key(u)
            if k not in self.cache and k not in new and len(new) < self.left:
                new[k] = u
        specs = {k: self.base.with_config(self.config(u)) for k, u in new.items()}
        values: dict[tuple[Any, ...], float] = {}
        best = self.best
        if self.pool is None:
            for k, s in specs.items():
                values[k] = self.objective(s)
                best = min(best, values[k])
                self._tick(len(values), best)
        else:
            futures = {self.pool.submit(self.objective, s): k for k, s in specs.items()}
            for fut in as_completed(futures):
                values[futures[fut]] = fut.result()
                best = min(best, values[futures[fut]])
                self._tick(len(values), best)
        for k in new:  # recorded in submission order: the result does not depend on the worker count
            self._record(k, new[k], values[k])
        return [self.cache.get(self.key(u), math.inf) for u in points]

    def _tick(self, done_in_batch: int, best: float) -> None:
        if self.progress is not None:
            self.progress(self.n_runs + done_in_batch, self.budget, best)

    def _record(self, k: tuple[Any, ...], u: np.ndarray, value: float) -> None:
        self.cache[k] = value
        self.n_runs += 1
        self.n_failed += not math.isfinite(value)
        self.history.append((self.config(u), value))
        if value < self.best:
            self.best, self.best_u = value, np.array(u, dtype=float)

    def compass(self) -> None:
        assert self.best_u is not None
        step = STEP_START
        d = len(self.axes)
        while step >= STEP_MIN and self.left > 0:
            centre, centre_value = self.best_u.copy(), self.best
            polls = []
            for i in range(d):
                for sgn in (1.0, -1.0):
                    u = centre.copy()
                    u[i] = min(max(u[i] + sgn * step, 0.0), 1.0)
                    if self.key(u) != self.key(centre):
                        polls.append(u)
            if not polls:
                step /= 2
                continue
            self.batch(polls)
            if not self.best < centre_value:
                step /= 2


def tune(base: RunSpec, budget: int, workers: int = 1, seed: int = 0, start: Mapping[str, Any] | None = None,
         progress: Progress | None = None, objective: Objective | None = None) -> TuneResult:
    """Minimise the ISE of ``base`` (its controller) over the tunable Config fields.

    ``start``: config overrides for the start point (and fixed values of non-tuned fields);
    ``budget``: simulations to run (>= 1); ``workers``: processes; ``objective``: the cost of
    a run (default :func:`evaluate`, the ISE; another is for testing the search itself).
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise TuningRunError(f"budget must be a positive integer, got {budget!r}")
    axes = axes_for(base.controller)
    if not axes:
        raise TuningRunError(f"controller {base.controller!r} has no tunable fields")
    cls = controller_class(base.controller).Config
    start_cfg = dataclasses.asdict(cls.from_mapping(dict(start or {})))
    u0 = np.array([a.encode(float(start_cfg[a.name])) for a in axes])
    rng = np.random.default_rng(seed)
    pool = _pool(min(workers, budget))
    try:
        tuner = _Tuner(base, axes, start_cfg, budget, pool, progress, objective or evaluate)
        start_ise = tuner.batch([u0])[0]
        if not math.isfinite(start_ise):
            raise TuningRunError(f"the start config of {base.controller!r} does not give a finite ISE")
        n_global = min(round(GLOBAL_FRACTION * budget), tuner.left)
        if n_global > 0:
            tuner.batch(list(latin_hypercube(n_global, len(axes), rng)))
        tuner.compass()
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    assert tuner.best_u is not None
    best_cfg = tuner.config(tuner.best_u)
    return TuneResult(base.controller, best_cfg, tuner.best, start_cfg, start_ise, tuner.n_runs, tuner.n_failed,
                      tuner.history)
