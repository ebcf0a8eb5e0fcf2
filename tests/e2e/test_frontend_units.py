"""The frontend's own unit tests (vitest: ring buffer, k0 contiguity, window metrics, message
parsing, backoff, CSV parsing) and its type check, run from pytest so `make test` covers them."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

FRONTEND = Path(__file__).resolve().parents[2] / "frontend"


def _npm() -> str:
    npm = shutil.which("npm")
    if npm is None or shutil.which("node") is None:
        pytest.skip("node/npm not installed")
    return npm


def test_vitest_units(frontend_dist: Path) -> None:
    proc = subprocess.run([_npm(), "test", "--silent"], cwd=FRONTEND, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert " passed" in proc.stdout and " failed" not in proc.stdout, proc.stdout[-2000:]


def test_typescript_typecheck(frontend_dist: Path) -> None:
    proc = subprocess.run([_npm(), "run", "--silent", "typecheck"], cwd=FRONTEND, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
