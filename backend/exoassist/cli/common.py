"""Argument helpers shared by ``simulate``, ``tune`` and ``reproduce`` (not a sub-command).

Every value is checked when parsed; a bad one gives exactly one stderr line naming the
argument (``exoassist <command>: error: argument --alpha: ...``) and exit code 2.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, NoReturn, cast

from ..control.base import ControllerError, controller_names
from ..model.params import ESTIMABLE, ParameterError, Parameters, load_parameters
from ..model.trajectory import BUILTIN_TRAJECTORIES, Trajectory, TrajectoryError, builtin_trajectory, harmonic_sum
from ..sim.csvio import check_writable
from ..sim.runner import MAX_DURATION
from ..sim.tuning_file import DEFAULT_TUNING_PATH, Tuning, TuningError, default_tuning, load_tuning
from .main import CliError

#: Control period limits [s] (those of SimulationConfig) and the default.
MIN_PERIOD, MAX_PERIOD, DEFAULT_PERIOD = 1e-3, 0.1, 0.005
TRAJECTORY_CHOICES = (*BUILTIN_TRAJECTORIES, "harmonics", "csv")


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (no usage block)."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def add_command(subparsers: Any, name: str, help: str, description: str) -> argparse.ArgumentParser:
    """A sub-command parser with one-line errors."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        name, help=help, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.__class__ = OneLineParser
    return p


# --- value types -----------------------------------------------------------------------------

def finite_float(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
                 unit: str = "") -> Callable[[str], float]:
    """An argparse type: a finite float in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        ok = (v > lo if lo_open else v >= lo) and v <= hi
        if not ok:
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(f"must lie in {left}{lo:g}, {hi:g}]{' ' + unit if unit else ''}, got {v:g}")
        return v
    parse.__name__ = "number"
    return parse


def positive_int(hi: int) -> Callable[[str], int]:
    """An argparse type: an integer in [1, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if not 1 <= v <= hi:
            raise argparse.ArgumentTypeError(f"must lie in [1, {hi}], got {v}")
        return v
    parse.__name__ = "integer"
    return parse


def harmonic_term(text: str) -> tuple[float, float, float]:
    """``A,W[,P]``: amplitude [rad], omega [rad/s], phase [rad] (default 0)."""
    parts = text.split(",")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"must be A,W or A,W,P (amplitude rad, omega rad/s, phase rad), got {text!r}")
    vals = []
    for name, part in zip(("amplitude", "omega", "phase"), parts, strict=False):
        try:
            v = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {part!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {part!r}")
        vals.append(v)
    if len(vals) == 2:
        vals.append(0.0)
    return vals[0], vals[1], vals[2]


def mismatch_term(text: str) -> tuple[str, float]:
    """``KEY=E``: the estimated parameter is true * (1 + E)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep:
        raise argparse.ArgumentTypeError(f"must be KEY=E, got {text!r}")
    if key not in ESTIMABLE:
        raise argparse.ArgumentTypeError(f"unknown parameter {key!r}; choose one of {', '.join(ESTIMABLE)}")
    try:
        e = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{key}: E must be a number, got {value!r}") from None
    if not math.isfinite(e) or not -0.9 <= e <= 0.9:
        raise argparse.ArgumentTypeError(f"{key}: E must lie in [-0.9, 0.9], got {value}")
    return key, e


# --- argument groups -------------------------------------------------------------------------

def add_controller_arg(p: argparse.ArgumentParser, choices: list[str] | None = None, required: bool = True) -> None:
    names = choices if choices is not None else controller_names()
    p.add_argument("--controller", choices=names, required=required,
                   help="force controller: " + ", ".join(names))


def add_trajectory_args(p: argparse.ArgumentParser, default: str | None = None) -> None:
    g = p.add_argument_group("arm trajectory")
    g.add_argument("--trajectory", choices=TRAJECTORY_CHOICES, default=default,
                   help="Traj.I (Eq. 25), Traj.II (Eq. 26), Traj.III (Traj.I at omega = 3 rad/s), "
                        "'harmonics' (give --harmonic), or 'csv' (give --trajectory-csv)")
    g.add_argument("--omega", type=finite_float(0.0, 20.0, lo_open=True, unit="rad/s"),
                   help="Traj.I frequency [rad/s] (default 1)")
    g.add_argument("--harmonic", type=harmonic_term, action="append", metavar="A,W[,P]",
                   help="one term A sin(W t + P) of a 'harmonics' trajectory [rad, rad/s, rad]; repeat for more")
    g.add_argument("--offset", type=finite_float(-2 * math.pi, 2 * math.pi, unit="rad"), default=None,
                   help="constant offset [rad] of a 'harmonics' trajectory (default 0)")
    g.add_argument("--trajectory-csv", metavar="FILE",
                   help="a CSV file of t [s], phi [rad] (implies --trajectory csv)")


def add_run_args(p: argparse.ArgumentParser, *, alpha_default: float | None, duration_default: float | None) -> None:
    p.add_argument("--alpha", type=finite_float(0.0, 1.0), default=alpha_default, required=alpha_default is None,
                   help="assistance coefficient in [0, 1]" + ("" if alpha_default is None else f" (default {alpha_default:g})"))
    p.add_argument("--duration", type=finite_float(0.0, MAX_DURATION, lo_open=True, unit="s"),
                   default=duration_default, required=duration_default is None,
                   help=f"simulated time [s], at most {MAX_DURATION:g}" +
                        ("" if duration_default is None else f" (default {duration_default:g})"))
    p.add_argument("--control-period", type=finite_float(MIN_PERIOD, MAX_PERIOD, unit="s"), default=DEFAULT_PERIOD,
                   metavar="S", help=f"control period [s] for every controller (default {DEFAULT_PERIOD:g})")


def add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", metavar="FILE",
                   help="parameter TOML with a [parameters] table (default models/fum_physio.toml)")
    p.add_argument("--mismatch", type=mismatch_term, action="append", metavar="KEY=E",
                   help="model mismatch: the controller's and F_sr's estimate of KEY is true * (1 + E); repeatable")


def add_tuning_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tuning", metavar="FILE",
                   help="tuning TOML, one [controller] table of Config fields each "
                        f"(default: the shipped {DEFAULT_TUNING_PATH.name} if present, else controller defaults)")
    g.add_argument("--no-tuning", action="store_true", help="use the controllers' built-in defaults")


# --- turning arguments into values -----------------------------------------------------------

def params_from(args: argparse.Namespace) -> Parameters:
    try:
        return load_parameters(args.params)
    except ParameterError as exc:
        raise CliError(f"--params: {exc}") from None


def mismatch_from(args: argparse.Namespace) -> dict[str, float]:
    return dict(args.mismatch or [])


def tuning_from(args: argparse.Namespace) -> Tuning:
    if getattr(args, "no_tuning", False):
        return {}
    try:
        return load_tuning(args.tuning) if args.tuning else default_tuning()
    except TuningError as exc:
        raise CliError(f"--tuning: {exc}") from None


def _csv_trajectory(path: str) -> Trajectory:
    try:
        from ..model.trajectory_csv import load_csv_trajectory
    except ImportError:
        raise CliError("--trajectory-csv: CSV trajectories are not available in this build") from None
    if not Path(path).is_file():
        raise CliError(f"--trajectory-csv: no such file {path}")
    try:
        traj = cast(Trajectory, load_csv_trajectory(path))
    except (TrajectoryError, ValueError, OSError) as exc:
        raise CliError(f"--trajectory-csv: {exc}") from None
    return traj


def trajectory_from(args: argparse.Namespace) -> Trajectory:
    """The trajectory the arguments describe; contradictions are refused by name."""
    kind = args.trajectory
    if args.trajectory_csv is not None:
        if kind not in (None, "csv"):
            raise CliError(f"--trajectory-csv: cannot be combined with --trajectory {kind}")
        kind = "csv"
    if kind is None:
        raise CliError("--trajectory: required")
    if args.omega is not None and kind != "I":
        raise CliError(f"--omega: only Traj.I takes an omega (Traj.III is Traj.I at 3 rad/s), not --trajectory {kind}")
    if args.harmonic and kind != "harmonics":
        raise CliError("--harmonic: only with --trajectory harmonics")
    if args.offset is not None and kind != "harmonics":
        raise CliError("--offset: only with --trajectory harmonics")
    try:
        if kind == "csv":
            if args.trajectory_csv is None:
                raise CliError("--trajectory-csv: required with --trajectory csv")
            return _csv_trajectory(args.trajectory_csv)
        if kind == "harmonics":
            if not args.harmonic:
                raise CliError("--harmonic: give at least one A,W[,P] term with --trajectory harmonics")
            return cast(Trajectory, harmonic_sum(args.harmonic, args.offset or 0.0))
        return cast(Trajectory, builtin_trajectory(kind, args.omega))
    except TrajectoryError as exc:
        flag = "--harmonic" if kind == "harmonics" else ("--omega" if args.omega is not None else "--trajectory")
        raise CliError(f"{flag}: {exc}") from None


def check_duration(args: argparse.Namespace) -> None:
    if args.duration < args.control_period:
        raise CliError(f"--duration: must be at least one control period ({args.control_period:g} s), got {args.duration:g}")


def check_out_file(path: str, flag: str = "--out") -> Path:
    try:
        return check_writable(path)
    except OSError as exc:
        raise CliError(f"{flag}: cannot write {path}: {exc}") from None


def controller_config(tuning: Tuning, name: str) -> dict[str, Any]:
    """Config overrides of controller ``name`` from a tuning (already validated on load)."""
    return dict(tuning.get(name, {}))


def controller_error(exc: ControllerError, from_file: bool) -> CliError:
    return CliError(f"{'--tuning' if from_file else '--controller'}: {exc}")


# --- progress --------------------------------------------------------------------------------

class ProgressBar:
    """A progress bar on stderr: redrawn in place on a terminal, a line every 10 % otherwise."""

    def __init__(self, label: str, stream: IO[str] | None = None, width: int = 30) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.t0 = time.monotonic()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_decile = -1

    def __call__(self, done: int, total: int, best: float) -> None:
        frac = done / total if total else 1.0
        elapsed = time.monotonic() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else math.nan
        fill = round(frac * self.width)
        text = (f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} "
                f"best ISE {best:.4g}  {elapsed:.0f}s elapsed, ~{eta:.0f}s left")
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= total else ""))
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or done >= total:
                self._last_decile = decile
                self.stream.write(text + "\n")
                self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
