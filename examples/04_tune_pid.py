"""Example 4: tune the PID by the ISE procedure (Eq. 24) on a small budget, then use the result.

    python examples/04_tune_pid.py [OUT_DIR]

Equivalent to ``exoassist tune --controller pid --trajectory I --duration 3 --budget 16 --out
OUT_DIR/tuning.toml`` followed by ``exoassist simulate ... --tuning OUT_DIR/tuning.toml``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from exoassist.cli.main import main as exoassist
from exoassist.sim.tuning_file import load_tuning


def main(out_dir: Path) -> int:
    tuning = out_dir / "tuning.toml"
    rc = exoassist(["tune", "--controller", "pid", "--trajectory", "I", "--duration", "3", "--budget", "16",
                    "--quiet", "--out", str(tuning)])
    if rc != 0:
        return rc
    print("tuned:", load_tuning(tuning)["pid"])
    return exoassist(["simulate", "--controller", "pid", "--trajectory", "I", "--alpha", "0.5", "--duration", "3",
                      "--tuning", str(tuning), "--out", str(out_dir / "pid_tuned.csv")])


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="exoassist-ex4-"))
    out.mkdir(parents=True, exist_ok=True)
    sys.exit(main(out))
