"""Example 1: one closed-loop run from Python, saved as CSV and plotted (headless, a few seconds).

    python examples/01_simulate_and_plot.py [OUT_DIR]

Builds the same run as

    exoassist simulate --controller nmpc --trajectory III --alpha 0.5 --duration 4 --out run.csv

(falling back to ``pid`` if this build has no ``nmpc``), prints its metrics and writes
run.csv and run.png into OUT_DIR (default: a new temporary directory).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from exoassist.control.base import controller_names
from exoassist.model.params import default_parameters
from exoassist.model.trajectory import traj_III
from exoassist.sim.csvio import write_rows_csv
from exoassist.sim.figures import fig_run
from exoassist.sim.metrics import compute_metrics
from exoassist.sim.runner import RunSpec, run
from exoassist.sim.tuning_file import default_tuning


def main(out_dir: Path) -> None:
    controller = "nmpc" if "nmpc" in controller_names() else "pid"
    params = default_parameters()
    spec = RunSpec(controller=controller, params=params, trajectory=traj_III(), alpha=0.5, duration=4.0,
                   control_period=0.005, controller_config=default_tuning().get(controller, {}))
    rows = run(spec)  # (n, 13) array, columns exoassist.sim.COLUMNS
    m = compute_metrics(rows, spec.control_period, params.F_m_min, params.F_m_max)
    print(f"{controller} on Traj.III, alpha 0.5, {spec.duration:g} s: ISE {m.ise:.4g} N^2 s, "
          f"rms error {m.rms_error:.4g} N, max |F_m| {m.max_abs_F_m:.4g} N, rms tau_h {m.rms_tau_h:.4g} N m")
    write_rows_csv(out_dir / "run.csv", rows)
    fig_run(out_dir / "run.png", rows, f"{controller.upper()} on Traj.III (ω = 3 rad/s), α = 0.5")
    print(f"wrote {out_dir / 'run.csv'} and {out_dir / 'run.png'}")


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="exoassist-ex1-"))
    out.mkdir(parents=True, exist_ok=True)
    main(out)
