"""``exoassist bench``: NMPC step times, closed-loop step times and real-time factors.

Measures, on Traj.III (omega 3 rad/s), alpha 0.5, the default control period:

* the NMPC step (``controller.make_step``: filling the preview, the compiled solve, warm start)
  median and p99 for several horizons n_p;
* the plain-CasADi reference: ``sqpmethod`` + ``qrqp``, 3 iterations, called from Python;
* the whole closed-loop step (NMPC + plant + logging the row) median and p99, and the real-time
  factor (simulated seconds per wall second), for ``nmpc`` and for ``none``;
* 60 s of Traj.III simulated with ``nmpc`` and with ``none`` (wall seconds, set-up included);
* optionally (``--fresh-cache``) the set-up time with an empty compile cache, in a new process.

Timings are wall-clock (``perf_counter_ns``) with the garbage collector on, as in real use; the
machine's load average is printed with them because other work on the machine inflates them.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from ..control.base import ControlContext, Controller, ControllerConfig, Observation, make_controller
from ..model.params import default_parameters
from ..model.trajectory import Trajectory, traj_III
from ..sim.simulation import Simulation, SimulationConfig
from .main import CliError

#: The issue's reference: plain CasADi sqpmethod + qrqp at n_p = 20 on a 2-core machine [ms].
REFERENCE_SOLVE_MS = 0.25


class Timed(Controller):
    """Delegates to ``inner`` and records the wall time of each make_step [ns]."""

    name = ""
    Config = ControllerConfig

    def __init__(self, inner: Controller) -> None:
        super().__init__(ControllerConfig())
        self.inner = inner
        self.times: list[int] = []

    def setup(self, ctx: ControlContext) -> None:
        super().setup(ctx)
        self.inner.setup(ctx)

    def reset(self) -> None:
        self.inner.reset()

    def prepare_preview(self, preview: object) -> None:
        prepare = getattr(self.inner, "prepare_preview", None)
        if prepare is not None:
            prepare(preview)

    def make_step(self, obs: Observation) -> float:
        t0 = time.perf_counter_ns()
        F = self.inner.make_step(obs)
        self.times.append(time.perf_counter_ns() - t0)
        return F

    def stats(self) -> dict[str, float]:
        return self.inner.stats()


def _sim(controller: Controller) -> Simulation:
    sim = Simulation(SimulationConfig(default_parameters(), cast(Trajectory, traj_III()), alpha=0.5), controller)
    sim.setup(check_duration=60.0)
    return sim


def _summary(ns: list[int] | np.ndarray) -> dict[str, float]:
    a = np.asarray(ns, dtype=float) / 1e3  # us
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max()),
            "n": float(a.size)}


def controller_step(config: dict[str, Any], seconds: float, warmup: float = 0.5) -> dict[str, float]:
    """Per-step times of the NMPC's make_step in the closed loop."""
    timed = Timed(make_controller("nmpc", config))
    sim = _sim(timed)
    sim.run(warmup)
    timed.times.clear()
    sim.run(seconds)
    out = _summary(timed.times)
    out["solver_failures"] = timed.stats().get("solver_failures", 0.0)
    return out


def closed_loop_step(controller: str, config: dict[str, Any], seconds: float, warmup: float = 0.5) -> dict[str, float]:
    """Per-step times of the whole closed-loop step (controller + plant + logging into an array)."""
    sim = _sim(make_controller(controller, config))
    sim.run(warmup)
    n = round(seconds / sim.config.control_period)
    log = np.empty((n, 13))
    times = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    t_start = clock()
    for i in range(n):
        t0 = clock()
        log[i] = sim.make_step()
        times[i] = clock() - t0
    wall = (clock() - t_start) / 1e9
    out = _summary(times)
    out["real_time_factor"] = seconds / wall
    return out


def long_run(controller: str, config: dict[str, Any], seconds: float) -> dict[str, float]:
    """Wall seconds of building and running ``seconds`` of Traj.III (warm compile cache)."""
    t0 = time.perf_counter()
    sim = Simulation(SimulationConfig(default_parameters(), cast(Trajectory, traj_III()), alpha=0.5), make_controller(controller, config))
    sim.setup(check_duration=seconds)
    t1 = time.perf_counter()
    sim.run(seconds)
    t2 = time.perf_counter()
    return {"setup_s": t1 - t0, "run_s": t2 - t1, "total_s": t2 - t0}


FRESH_SNIPPET = """
import time, json
t0 = time.perf_counter()
from exoassist.control.base import make_controller
from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_III
from exoassist.sim.simulation import Simulation, SimulationConfig
sim = Simulation(SimulationConfig(default_parameters(), traj_III(), alpha=0.5), make_controller("nmpc", CONFIG))
sim.setup(check_duration=1.0)
sim.run(0.1)
print(json.dumps({"fresh_setup_s": time.perf_counter() - t0, "compiled": sim.controller.stats().get("compiled")}))
"""


def fresh_cache_setup(config: dict[str, Any]) -> dict[str, float]:
    """Import + set-up + 0.1 s of an NMPC run in a new process with an empty compile cache."""
    with tempfile.TemporaryDirectory(prefix="exoassist-bench-cache-") as tmp:
        env = dict(os.environ, EXOASSIST_CACHE=tmp)
        code = FRESH_SNIPPET.replace("CONFIG", repr(config))
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    if proc.returncode != 0:
        raise CliError(f"--fresh-cache: the set-up failed: {proc.stderr.strip().splitlines()[-1:]}")
    result: dict[str, float] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def _machine() -> dict[str, Any]:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "cpu": model or platform.processor(), "python": platform.python_version(),
            "load_avg": list(os.getloadavg())}


def run_bench(args: argparse.Namespace, say: Callable[[str], None] = print) -> dict[str, Any]:
    """All measurements, printed as they come; returns them as a dict."""
    from ..sim.tuning_file import TuningError, default_tuning

    try:
        tuned = {} if args.no_tuning else dict(default_tuning().get("nmpc", {}))
    except TuningError as exc:
        raise CliError(f"models/tuning.toml: {exc}") from None
    res: dict[str, Any] = {"machine": _machine(), "nmpc_config": tuned}
    m = res["machine"]
    say(f"machine: {m['cpus']} CPUs, {m['cpu']}; load average {m['load_avg'][0]:.2f} {m['load_avg'][1]:.2f} "
        f"{m['load_avg'][2]:.2f} (other work on the machine inflates every number)")
    say(f"run: Traj.III, alpha 0.5, control period 5 ms, nmpc settings {tuned or 'defaults'}, {args.seconds:g} s each")
    gc.collect()

    res["nmpc_step"] = {}
    say("\nNMPC step (make_step: preview + compiled RTI solve + warm start), us:")
    for n_p in args.horizons:
        r = controller_step({**tuned, "n_p": n_p}, args.seconds)
        res["nmpc_step"][str(n_p)] = r
        say(f"  n_p = {n_p:3d}: median {r['median_us']:7.1f}  p99 {r['p99_us']:7.1f}  max {r['max_us']:8.1f}"
            f"  failures {r['solver_failures']:.0f}")
    ref = controller_step({**tuned, "n_p": 20, "solver": "sqpmethod", "sqp_iter": 3}, min(args.seconds, 2.0))
    res["reference_sqpmethod"] = ref
    say(f"  reference, plain CasADi sqpmethod+qrqp, 3 iterations, n_p = 20: median {ref['median_us']:7.1f}  "
        f"p99 {ref['p99_us']:7.1f}")

    say("\nwhole closed-loop step (controller + plant + logging the row), us:")
    for name, cfg in (("nmpc", tuned), ("none", {})):
        r = closed_loop_step(name, cfg, args.seconds)
        res[f"closed_loop_{name}"] = r
        say(f"  {name:5s}: median {r['median_us']:7.1f}  p99 {r['p99_us']:7.1f}  max {r['max_us']:8.1f}  "
            f"real-time factor {r['real_time_factor']:8.1f}")

    say(f"\n{args.long:g} s of Traj.III (set-up + run, warm compile cache), wall s:")
    for name, cfg in (("nmpc", tuned), ("none", {})):
        r = long_run(name, cfg, args.long)
        res[f"long_{name}"] = r
        say(f"  {name:5s}: total {r['total_s']:6.2f}  (set-up {r['setup_s']:5.2f}, run {r['run_s']:5.2f})")

    if args.fresh_cache:
        r = fresh_cache_setup(tuned)
        res["fresh_cache"] = r
        say(f"\nfirst set-up with an empty compile cache (new process, import + compile + 0.1 s): "
            f"{r['fresh_setup_s']:.1f} s (compiled: {bool(r.get('compiled'))})")

    cl = res["closed_loop_nmpc"]["median_us"]
    half_ref = 0.5 * REFERENCE_SOLVE_MS * 1e3
    half_live = 0.5 * ref["median_us"]
    delta = res["long_nmpc"]["total_s"] - res["long_none"]["total_s"]
    res["targets"] = {
        "closed_loop_median_us": cl, "half_reference_us": half_ref, "half_measured_reference_us": half_live,
        "long_run_delta_s": delta,
        "met": bool(cl <= half_ref and cl <= half_live and delta <= 1.0),
    }
    res["machine"]["load_avg_after"] = list(os.getloadavg())
    say("\ntargets:")
    say(f"  closed-loop step median {cl:.1f} us <= half the 0.25 ms reference ({half_ref:.0f} us): "
        f"{'yes' if cl <= half_ref else 'NO'}; <= half the measured reference ({half_live:.0f} us): "
        f"{'yes' if cl <= half_live else 'NO'}")
    say(f"  {args.long:g} s with nmpc minus with none: {delta:+.2f} s <= 1 s: {'yes' if delta <= 1.0 else 'NO'}")
    la = res["machine"]["load_avg_after"]
    say(f"  load average after: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    return res


def _horizons(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(not 5 <= v <= 80 for v in values):
        raise argparse.ArgumentTypeError(f"each horizon must lie in [5, 80], got {text!r}")
    return values


def _seconds(lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must lie in [{lo:g}, {hi:g}] s, got {text}")
        return v

    return parse


def main(args: argparse.Namespace) -> int:
    res = run_bench(args)
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise CliError(f"--json: cannot write {args.json}: {exc}") from None
    return 0


def register(subparsers: Any) -> None:
    from .common import add_command

    p = add_command(subparsers, "bench", "NMPC and closed-loop step times, real-time factor",
                    __doc__ or "")
    p.add_argument("--seconds", type=_seconds(0.5, 600.0), default=20.0,
                   help="simulated seconds per step-time measurement (default 20)")
    p.add_argument("--long", type=_seconds(1.0, 600.0), default=60.0,
                   help="simulated seconds of the nmpc-vs-none run (default 60)")
    p.add_argument("--horizons", type=_horizons, default=[10, 20, 40], help="NMPC horizons n_p (default 10,20,40)")
    p.add_argument("--fresh-cache", action="store_true",
                   help="also time the first set-up with an empty compile cache (compiles, takes a while)")
    p.add_argument("--no-tuning", action="store_true", help="NMPC defaults instead of models/tuning.toml")
    p.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    p.set_defaults(func=main)
