"""``exoassist simulate``: one closed-loop run written as CSV, one row per control period."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ..control.base import ControllerError
from ..model.trajectory import TrajectoryError
from ..sim.columns import COLUMNS
from ..sim.csvio import write_rows_csv
from ..sim.metrics import compute_metrics
from ..sim.runner import RunSpec, build_simulation
from ..sim.simulation import SimulationError
from . import common
from .main import CliError

DESCRIPTION = f"""\
Simulate the assistive strategy: the arm follows the prescribed trajectory, the FUM-LSEA
force controller tracks F_sr = alpha tau_req / moment arm (Eq. 13).

Writes one CSV row per control period with the header
  {",".join(COLUMNS)}
(SI units: s, rad, rad/s, rad/s^2, m, m/s, N, N m; error = F_sr - F_s). Row k is the state at
t_k = k T and the motor force F_m applied from t_k over the next period. The run has
round(duration / T) rows and starts with the spring unloaded (F_s = 0).

Controller settings come from --tuning FILE (one [controller] table), by default the shipped
models/tuning.toml if present, else the controllers' own defaults (--no-tuning).

examples:
  exoassist simulate --controller nmpc --trajectory III --alpha 0.5 --duration 10 --out run.csv
  exoassist simulate --controller pid --trajectory I --omega 2 --alpha 0.3 --duration 5 --out pid.csv
  exoassist simulate --controller none --trajectory harmonics --harmonic 0.3,1 --harmonic 0.1,4,0.5 \\
      --offset -0.4 --alpha 0 --duration 5 --out passive.csv
"""


def register(subparsers: Any) -> None:
    p = common.add_command(subparsers, "simulate", help="run one closed-loop simulation, write CSV",
                           description=DESCRIPTION)
    common.add_controller_arg(p)
    common.add_trajectory_args(p)
    common.add_run_args(p, alpha_default=None, duration_default=None)
    common.add_model_args(p)
    common.add_tuning_args(p)
    p.add_argument("--out", required=True, metavar="FILE.csv", help="CSV file to write (replaced atomically)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=main)


def spec_from(args: argparse.Namespace) -> RunSpec:
    """Everything checked, in argument order, before anything runs."""
    params = common.params_from(args)
    mismatch = common.mismatch_from(args)
    try:
        params.with_mismatch(mismatch)
    except Exception as exc:  # ParameterError naming the key
        raise CliError(f"--mismatch: {exc}") from None
    tuning = common.tuning_from(args)
    traj = common.trajectory_from(args)
    common.check_duration(args)
    return RunSpec(controller=args.controller, params=params, trajectory=traj, alpha=args.alpha,
                   duration=args.duration, control_period=args.control_period,
                   controller_config=common.controller_config(tuning, args.controller), mismatch=mismatch)


def main(args: argparse.Namespace) -> int:
    spec = spec_from(args)
    out = common.check_out_file(args.out)
    try:
        sim = build_simulation(spec)
    except ControllerError as exc:
        raise common.controller_error(exc, from_file=bool(spec.controller_config)) from None
    except TrajectoryError as exc:
        raise CliError(f"--trajectory: {exc}") from None
    try:
        rows = sim.run(spec.duration)
    except SimulationError as exc:
        raise CliError(f"simulation failed: {exc}") from None
    try:
        write_rows_csv(out, rows)
    except OSError as exc:
        raise CliError(f"--out: cannot write {out}: {exc}") from None
    if not args.quiet:
        m = compute_metrics(rows, spec.control_period, spec.params.F_m_min, spec.params.F_m_max)
        print(f"wrote {rows.shape[0]} rows to {out}: ISE {m.ise:.4g} N^2 s, rms error {m.rms_error:.4g} N, "
              f"max |F_m| {m.max_abs_F_m:.4g} N, saturated {100 * m.saturated_fraction:.1f} %", file=sys.stdout)
    return 0
