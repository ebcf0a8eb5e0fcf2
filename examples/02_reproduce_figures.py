"""Example 2: the paper's Figs. 5-8, metrics.csv and report.md, on shortened runs.

    python examples/02_reproduce_figures.py [OUT_DIR] [DURATION_S]

Runs ``exoassist reproduce --out OUT_DIR --duration DURATION_S`` (default 3 s so it takes
seconds; the full reproduction is ``exoassist reproduce --out DIR``, 10 s runs) and prints
each claim's verdict from report.md.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from exoassist.cli.main import main as exoassist


def main(out_dir: Path, duration: float) -> int:
    rc = exoassist(["reproduce", "--out", str(out_dir), "--duration", f"{duration:g}", "--quiet"])
    if rc != 0:
        return rc
    report = (out_dir / "report.md").read_text(encoding="utf-8")
    for line in report.splitlines():
        if line.startswith("## Claim") or "→ **" in line:
            print(line)
    return 0


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="exoassist-ex2-"))
    sys.exit(main(out, float(sys.argv[2]) if len(sys.argv) > 2 else 3.0))
