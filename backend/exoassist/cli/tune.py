"""``exoassist tune``: minimise the ISE (Eq. 24) of a controller over its tunable Config fields."""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from datetime import date
from pathlib import Path
from typing import Any

from .. import __version__
from ..control.base import ControllerError, controller_class, controller_names
from ..model.trajectory import TrajectoryError
from ..sim.csvio import write_text_atomic
from ..sim.runner import RunSpec, build_simulation
from ..sim.tuning import TuneResult, TuningRunError, axes_for, default_workers, tune
from ..sim.tuning_file import merged_text
from . import common
from .main import CliError

DEFAULT_BUDGET = 120
DEFAULT_DURATION = 10.0
DEFAULT_ALPHA = 0.5

DESCRIPTION = f"""\
Tune a controller by simulation: minimise ISE = integral of (F_sr - F_s)^2 dt (Eq. 24) over the
controller's tunable Config fields (their ranges and log/integer hints come from the Config).

Method: the start point (the controller's defaults), a Latin hypercube over ~40 % of the budget,
then a parallel compass search (poll +- step on every field, halve the step when nothing
improves); fields marked log are searched in log space. --budget is the number of simulations
run; they run in --workers processes. Deterministic for a given --seed (and worker-count independent).

The result is written as a [controller] table into --out (other tables in the file are kept),
with comment lines giving the exact command and the ISE; pass the file to `simulate` and
`reproduce` with --tuning.

example:
  exoassist tune --controller pid --trajectory I --budget {DEFAULT_BUDGET} --out tuning.toml
"""


def register(subparsers: Any) -> None:
    p = common.add_command(subparsers, "tune", help="tune a controller by minimising the ISE (Eq. 24)",
                           description=DESCRIPTION)
    tunable = [n for n in controller_names() if axes_for(n)]
    common.add_controller_arg(p, tunable)
    common.add_trajectory_args(p)
    common.add_run_args(p, alpha_default=DEFAULT_ALPHA, duration_default=DEFAULT_DURATION)
    common.add_model_args(p)
    p.add_argument("--budget", type=common.positive_int(100_000), default=DEFAULT_BUDGET,
                   help=f"simulations to run (default {DEFAULT_BUDGET})")
    p.add_argument("--workers", type=common.positive_int(256), default=None,
                   help="worker processes (default: the available cores)")
    p.add_argument("--seed", type=common.positive_int(2**31 - 1), default=1, help="random seed (default 1)")
    p.add_argument("--out", default="tuning.toml", metavar="FILE",
                   help="tuning TOML to write or update (default ./tuning.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def canonical_command(args: argparse.Namespace) -> str:
    """The command that reproduces this tuning, every default spelled out."""
    parts = ["exoassist", "tune", "--controller", args.controller]
    if args.trajectory_csv is not None:
        parts += ["--trajectory-csv", args.trajectory_csv]
    else:
        parts += ["--trajectory", args.trajectory]
    if args.omega is not None:
        parts += ["--omega", f"{args.omega:g}"]
    for a, w, ph in args.harmonic or []:
        parts += ["--harmonic", f"{a:g},{w:g},{ph:g}"]
    if args.offset is not None:
        parts += ["--offset", f"{args.offset:g}"]
    parts += ["--alpha", f"{args.alpha:g}", "--duration", f"{args.duration:g}",
              "--control-period", f"{args.control_period:g}"]
    if args.params:
        parts += ["--params", args.params]
    for k, e in args.mismatch or []:
        parts += ["--mismatch", f"{k}={e:g}"]
    parts += ["--budget", str(args.budget), "--seed", str(args.seed), "--out", args.out]
    return shlex.join(parts)


def at_bounds(res: TuneResult) -> list[str]:
    """Tuned fields that ended on an end of their range (the optimum may lie beyond it)."""
    out = []
    for a in axes_for(res.controller):
        v = float(res.best_config[a.name])
        if math.isclose(v, a.lo, rel_tol=1e-9, abs_tol=1e-300) or math.isclose(v, a.hi, rel_tol=1e-9):
            out.append(f"{a.name} = {v:g} (range [{a.lo:g}, {a.hi:g}])")
    return out


def comments_for(args: argparse.Namespace, res: TuneResult, workers: int) -> list[str]:
    tuned = [a.name for a in axes_for(res.controller)]
    bounds = at_bounds(res)
    extra = [f"[{res.controller}] at the end of its range: {'; '.join(bounds)}"] if bounds else []
    return [
        f"[{res.controller}] made by: {canonical_command(args)}",
        f"[{res.controller}] (exoassist {__version__}, {date.today().isoformat()}, {workers} workers; "
        f"tuned fields: {', '.join(tuned)})",
        f"[{res.controller}] ISE {res.best_ise:.6g} N^2 s over {args.duration:g} s "
        f"(controller defaults: {res.start_ise:.6g} N^2 s); {res.n_runs} simulations, {res.n_failed} failed",
        f"[{res.controller}] other fields at the controller's defaults when tuned: "
        + (", ".join(f"{k} = {v}" for k, v in res.best_config.items() if k not in tuned) or "none"),
        *extra,
    ]


PREAMBLE = """\
# Tuned controller settings: one [controller] table of that controller's Config fields.
# Each table was produced by `exoassist tune` (the command is in the comment above it): ISE of
# Eq. (24) minimised by simulation, same procedure, trajectory, alpha, duration and control period
# for every controller. Use with `exoassist simulate --tuning FILE` / `exoassist reproduce --tuning FILE`.
"""


def main(args: argparse.Namespace) -> int:
    params = common.params_from(args)
    mismatch = common.mismatch_from(args)
    traj = common.trajectory_from(args)
    common.check_duration(args)
    out = common.check_out_file(args.out)
    existing = None
    if out.exists():
        try:
            existing = out.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise CliError(f"--out: cannot read the existing {out}: {exc}") from None
    base = RunSpec(controller=args.controller, params=params, trajectory=traj, alpha=args.alpha,
                   duration=args.duration, control_period=args.control_period, mismatch=mismatch)
    try:  # fail fast, in this process, on anything the runs would all trip over
        build_simulation(RunSpec(args.controller, params, traj, args.alpha, args.control_period,
                                 args.control_period, {}, mismatch))
    except TrajectoryError as exc:
        raise CliError(f"--trajectory: {exc}") from None
    except ControllerError as exc:
        raise CliError(f"--controller: {exc}") from None
    workers = args.workers or default_workers()
    bar = None if args.quiet else common.ProgressBar(f"tune {args.controller}")
    try:
        res = tune(base, budget=args.budget, workers=workers, seed=args.seed, progress=bar)
    except TuningRunError as exc:
        raise CliError(f"--controller: {exc}") from None
    cls = controller_class(args.controller).Config
    defaults = cls().as_dict()
    tuned_names = [a.name for a in axes_for(args.controller)]
    values = {k: res.best_config[k] for k in tuned_names}  # the other fields stay the controller's defaults
    try:
        text = merged_text(existing, args.controller, values, comments_for(args, res, workers), PREAMBLE)
    except Exception as exc:
        raise CliError(f"--out: the existing {out} cannot be updated: {exc}") from None
    try:
        write_text_atomic(out, text)
    except OSError as exc:
        raise CliError(f"--out: cannot write {out}: {exc}") from None
    changed = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v}"
                        for k, v in values.items() if k in {a.name for a in axes_for(args.controller)})
    gain = res.start_ise / res.best_ise if res.best_ise > 0 and math.isfinite(res.start_ise) else math.inf
    print(f"{args.controller}: ISE {res.best_ise:.6g} N^2 s (defaults {res.start_ise:.6g}, x{gain:.3g} better) "
          f"after {res.n_runs} simulations; {changed}", file=sys.stdout)
    for b in at_bounds(res):
        print(f"note: {b} ended at the end of its range; the ISE optimum may lie beyond it", file=sys.stdout)
    print(f"wrote [{args.controller}] to {Path(out)} (defaults were: "
          + ", ".join(f"{a.name} = {defaults[a.name]}" for a in axes_for(args.controller)) + ")", file=sys.stdout)
    return 0
