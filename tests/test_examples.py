"""Every example under examples/ runs headless and produces what it says (short runs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from exoassist.control.base import controller_names

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = sorted(EXAMPLES.glob("[0-9][0-9]_*.py"))
NEEDS_ALL = {"02_reproduce_figures.py"}


def test_examples_are_numbered_and_present() -> None:
    names = [p.name for p in SCRIPTS]
    assert names[:3] == ["01_simulate_and_plot.py", "02_reproduce_figures.py", "03_custom_controller.py"]
    assert [int(n[:2]) for n in names] == list(range(1, len(names) + 1))


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_example_runs(script: Path, tmp_path: Path) -> None:
    if script.name in NEEDS_ALL and not {"nmpc", "dmc", "pid"} <= set(controller_names()):
        pytest.skip("needs nmpc, dmc and pid")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    env.pop("DISPLAY", None)
    r = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True, text=True, timeout=180,
                       env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip(), "an example should say what it did"
    if script.name == "01_simulate_and_plot.py":
        assert (tmp_path / "run.csv").read_text().startswith("t,phi,dphi,ddphi,y_m,dy_m,F_m,F_s,F_sr,error,")
        assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if script.name == "02_reproduce_figures.py":
        for name in ("fig5.png", "fig6.png", "fig7.png", "fig8.png", "metrics.csv", "report.md"):
            assert (tmp_path / name).is_file()
    if script.name == "04_tune_pid.py":
        assert (tmp_path / "tuning.toml").is_file() and (tmp_path / "pid_tuned.csv").is_file()
