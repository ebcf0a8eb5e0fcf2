"""Closed-loop speed benchmark: the same measurements as ``exoassist bench`` (see its --help).

Usage: .venv/bin/python benchmarks/bench_closed_loop.py [--seconds S] [--long S] [--fresh-cache] [--json FILE]
"""

from __future__ import annotations

import sys

from exoassist.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
