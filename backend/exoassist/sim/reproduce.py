"""The paper's Sec. V experiments: the runs, run in parallel processes, and their metrics.

Runs (all at one control period, one duration, the same plant):

* Fig. 5: the proposed strategy (``nmpc``) on Traj.I and Traj.II for alpha in 0, 0.3, 0.5, 0.65;
* Figs. 6-8 and the comparison: ``nmpc``, ``dmc``, ``pid`` and ``none`` on Traj.I and Traj.III at
  alpha = :data:`COMPARISON_ALPHA` (the paper does not state the alpha of Figs. 6-8).

Each controller takes its table of the tuning (``exoassist tune``), else its own defaults.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from ..model.params import Parameters
from ..model.trajectory import Trajectory, builtin_trajectory
from .metrics import METRIC_NAMES, RunMetrics, compute_metrics
from .runner import RunSpec, run
from .tuning_file import Tuning

FloatArray = NDArray[np.float64]

FIG5_ALPHAS: tuple[float, ...] = (0.0, 0.3, 0.5, 0.65)
FIG5_TRAJECTORIES: tuple[str, ...] = ("I", "II")
FIG5_CONTROLLER = "nmpc"
COMPARISON_ALPHA = 0.5
COMPARISON_TRAJECTORIES: tuple[str, ...] = ("I", "III")
COMPARISON_CONTROLLERS: tuple[str, ...] = ("nmpc", "dmc", "pid", "none")
DEFAULT_DURATION = 10.0

#: Columns of metrics.csv, exactly.
METRICS_COLUMNS: tuple[str, ...] = ("controller", "trajectory", "alpha", *METRIC_NAMES)

#: Rough relative cost of a step per controller, to start the slow runs first.
_COST = {"nmpc": 4.0, "dmc": 4.0, "pid": 1.0, "none": 1.0}


@dataclass(frozen=True)
class Key:
    """Which run: controller name, trajectory name, alpha."""

    controller: str
    trajectory: str
    alpha: float


@dataclass
class Result:
    """One finished run: its spec, rows, metrics and wall time [s]."""

    key: Key
    spec: RunSpec
    rows: FloatArray
    metrics: RunMetrics
    seconds: float


def plan(params: Parameters, tuning: Tuning, duration: float = DEFAULT_DURATION, control_period: float = 0.005,
         comparison: Sequence[str] = COMPARISON_CONTROLLERS, fig5_controller: str = FIG5_CONTROLLER) -> dict[Key, RunSpec]:
    """Every run of the reproduction, keyed; duplicates (nmpc on Traj.I at 0.5) appear once."""
    runs: dict[Key, RunSpec] = {}

    def add(controller: str, traj: str, alpha: float) -> None:
        key = Key(controller, traj, alpha)
        runs.setdefault(key, RunSpec(controller=controller, params=params, trajectory=cast(Trajectory, builtin_trajectory(traj)),
                                     alpha=alpha, duration=duration, control_period=control_period,
                                     controller_config=dict(tuning.get(controller, {}))))

    for traj in FIG5_TRAJECTORIES:
        for a in FIG5_ALPHAS:
            add(fig5_controller, traj, a)
    for traj in COMPARISON_TRAJECTORIES:
        for c in comparison:
            add(c, traj, COMPARISON_ALPHA)
    return runs


def _timed_run(spec: RunSpec) -> tuple[FloatArray, float]:
    t0 = time.perf_counter()
    rows = run(spec)
    return rows, time.perf_counter() - t0


def run_all(runs: Mapping[Key, RunSpec], workers: int,
            progress: Callable[[int, int, Key], None] | None = None) -> dict[Key, Result]:
    """Run every spec (slowest first) in ``workers`` processes; results keyed like ``runs``."""
    order = sorted(runs, key=lambda k: -_COST.get(k.controller, 2.0) * runs[k].n_rows)
    out: dict[Key, Result] = {}

    def finish(key: Key, rows: FloatArray, seconds: float) -> None:
        spec = runs[key]
        out[key] = Result(key, spec, rows, compute_metrics(rows, spec.control_period, spec.params.F_m_min,
                                                           spec.params.F_m_max), seconds)
        if progress is not None:
            progress(len(out), len(runs), key)

    if workers <= 1:
        for key in order:
            finish(key, *_timed_run(runs[key]))
    else:
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() and sys.platform != "darwin" else "spawn"
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method)) as pool:
            futures = {pool.submit(_timed_run, runs[k]): k for k in order}
            for fut in as_completed(futures):
                finish(futures[fut], *fut.result())
    return {k: out[k] for k in runs}


def metrics_records(results: Mapping[Key, Result]) -> list[dict[str, Any]]:
    """metrics.csv rows, in plan order."""
    recs = []
    for key, res in results.items():
        rec: dict[str, Any] = {"controller": key.controller, "trajectory": key.trajectory, "alpha": key.alpha}
        rec.update(res.metrics.csv_values())
        recs.append(rec)
    return recs


def check_output_dir(path: str | Path, create: bool = True) -> Path:
    """Raise OSError unless ``path`` is (or can be created as) a writable directory; create it if asked."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OSError(f"{p} exists and is not a directory")
    ancestor = p
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OSError(f"{ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise OSError(f"{ancestor} is not writable")
    if create:
        p.mkdir(parents=True, exist_ok=True)
    return p
