"""``exoassist reproduce``: rerun the paper's Sec. V experiments; figures, metrics.csv, report.md."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from ..control.base import ControllerError, controller_names
from ..model.params import DEFAULT_PARAMS_PATH
from ..model.trajectory import TrajectoryError
from ..sim import figures
from ..sim.csvio import write_table_csv, write_text_atomic
from ..sim.report import build_report
from ..sim.reproduce import (
    COMPARISON_ALPHA,
    COMPARISON_CONTROLLERS,
    COMPARISON_TRAJECTORIES,
    DEFAULT_DURATION,
    FIG5_ALPHAS,
    FIG5_CONTROLLER,
    FIG5_TRAJECTORIES,
    METRICS_COLUMNS,
    Key,
    check_output_dir,
    metrics_records,
    plan,
    run_all,
)
from ..sim.runner import build_simulation
from ..sim.simulation import SimulationError
from ..sim.tuning import default_workers
from ..sim.tuning_file import DEFAULT_TUNING_PATH
from . import common
from .main import CliError

DESCRIPTION = f"""\
Rerun the paper's experiments (Sec. V) and write into --out DIR:
  fig5.png     tau_h for alpha {", ".join(f"{a:g}" for a in FIG5_ALPHAS)} on Traj.I and Traj.II ({FIG5_CONTROLLER})
  fig6.png     F_sr and F_s, NMPC vs PID, Traj.I and Traj.III (alpha {COMPARISON_ALPHA:g})
  fig7.png     force errors;  fig8.png  F_m with the force limits
  metrics.csv  one row per run: {",".join(METRICS_COLUMNS)}
  report.md    each of the paper's claims, and whether these numbers confirm it
Runs go to parallel processes (--workers, default the available cores). Controllers take their
table of --tuning FILE (default: the shipped models/tuning.toml if present, else their defaults).

example:
  exoassist reproduce --out out/reproduce
"""


def register(subparsers: Any) -> None:
    p = common.add_command(subparsers, "reproduce", help="rerun the paper's experiments: figures, metrics, report",
                           description=DESCRIPTION)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if missing)")
    p.add_argument("--duration", type=common.finite_float(0.0, 120.0, lo_open=True, unit="s"),
                   default=DEFAULT_DURATION, help=f"simulated time of every run [s] (default {DEFAULT_DURATION:g})")
    p.add_argument("--control-period", type=common.finite_float(common.MIN_PERIOD, common.MAX_PERIOD, unit="s"),
                   default=common.DEFAULT_PERIOD, metavar="S",
                   help=f"control period [s] of every controller (default {common.DEFAULT_PERIOD:g})")
    p.add_argument("--params", metavar="FILE", help="parameter TOML (default models/fum_physio.toml)")
    common.add_tuning_args(p)
    p.add_argument("--workers", type=common.positive_int(256), default=None,
                   help="worker processes (default: the available cores)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    params = common.params_from(args)
    tuning = common.tuning_from(args)
    if args.duration < args.control_period:
        raise CliError(f"--duration: must be at least one control period ({args.control_period:g} s)")
    try:
        out = check_output_dir(args.out, create=False)
    except OSError as exc:
        raise CliError(f"--out: cannot use {args.out} as the output directory: {exc}") from None
    missing = [c for c in {FIG5_CONTROLLER, *COMPARISON_CONTROLLERS} if c not in controller_names()]
    if missing:
        raise CliError(f"controller {', '.join(sorted(missing))} not available in this build")
    runs = plan(params, tuning, args.duration, args.control_period)
    for spec in {(s.controller, s.trajectory.name): s for s in runs.values()}.values():
        try:  # refuse a bad tuning or trajectory before starting the pool
            build_simulation(spec.__class__(spec.controller, spec.params, spec.trajectory, spec.alpha,
                                            args.control_period, args.control_period, spec.controller_config))
        except ControllerError as exc:
            raise CliError(f"--tuning: [{spec.controller}] {exc}") from None
        except TrajectoryError as exc:
            raise CliError(f"--params: {exc}") from None
    try:
        check_output_dir(out, create=True)
    except OSError as exc:
        raise CliError(f"--out: cannot create {out}: {exc}") from None
    workers = args.workers or default_workers()

    def progress(done: int, total: int, key: Key) -> None:
        if not args.quiet:
            print(f"reproduce: {done}/{total} {key.controller} Traj.{key.trajectory} alpha {key.alpha:g}",
                  file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        results = run_all(runs, workers, progress)
    except SimulationError as exc:
        raise CliError(f"simulation failed: {exc}") from None
    wall = time.perf_counter() - t0

    rows = {k: r.rows for k, r in results.items()}
    figures.fig_tau_h(out / "fig5.png", {(k.trajectory, k.alpha): v for k, v in rows.items()
                                         if k.controller == FIG5_CONTROLLER and k.trajectory in FIG5_TRAJECTORIES},
                      FIG5_TRAJECTORIES, FIG5_ALPHAS, FIG5_CONTROLLER)
    cmp_rows = {(k.controller, k.trajectory): v for k, v in rows.items() if k.alpha == COMPARISON_ALPHA
                and k.trajectory in COMPARISON_TRAJECTORIES}
    pair = ["nmpc", "pid"]
    figures.fig_force(out / "fig6.png", cmp_rows, COMPARISON_TRAJECTORIES, pair)
    figures.fig_error(out / "fig7.png", cmp_rows, COMPARISON_TRAJECTORIES, pair)
    figures.fig_effort(out / "fig8.png", cmp_rows, COMPARISON_TRAJECTORIES, pair, params.F_m_min, params.F_m_max)
    write_table_csv(out / "metrics.csv", metrics_records(results), METRICS_COLUMNS)

    if args.no_tuning:
        tuning_path, source = None, "the controllers' built-in defaults (--no-tuning)"
    elif args.tuning:
        tuning_path, source = Path(args.tuning), f"`{args.tuning}` (--tuning)"
    elif DEFAULT_TUNING_PATH.is_file():
        tuning_path, source = DEFAULT_TUNING_PATH, "the shipped `models/tuning.toml`"
    else:
        tuning_path, source = None, "the controllers' built-in defaults (no models/tuning.toml)"
    params_source = f"`{args.params}`" if args.params else f"`models/{DEFAULT_PARAMS_PATH.name}`"
    report = build_report(results, tuning_source=source, tuning_path=tuning_path, tuned_controllers=sorted(tuning),
                          params_source=params_source, wall_seconds=wall, workers=workers)
    write_text_atomic(out / "report.md", report)
    total = time.perf_counter() - t0
    print(f"reproduce: {len(results)} runs in {wall:.1f} s ({total:.1f} s with figures); wrote fig5-8.png, "
          f"metrics.csv, report.md to {out}", file=sys.stdout)
    return 0
