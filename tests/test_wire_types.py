"""The frontend's TypeScript wire types are generated from the pydantic schema and committed.

Regenerates frontend/src/generated/wire.ts into a temporary directory with the frontend's own
generator (npm run gen-types = frontend/scripts/gen-types.mjs) and fails when it differs from
the committed file, i.e. when backend/exoassist/service/schema.py changed without regenerating.
"""

from __future__ import annotations

import difflib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FRONTEND = ROOT / "frontend"
COMMITTED = FRONTEND / "src" / "generated" / "wire.ts"


def _ensure_node_modules() -> None:
    if (FRONTEND / "node_modules" / "json-schema-to-typescript").is_dir():
        return
    npm = shutil.which("npm")
    if npm is None:
        pytest.skip("npm is not installed")
    subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=FRONTEND, check=True, capture_output=True, timeout=600)


def test_generated_wire_types_match_schema(tmp_path: Path) -> None:
    if shutil.which("node") is None:
        pytest.skip("node is not installed: cannot run the TypeScript generator")
    _ensure_node_modules()
    proc = subprocess.run(
        ["node", str(FRONTEND / "scripts" / "gen-types.mjs"), str(tmp_path)],
        cwd=FRONTEND, capture_output=True, text=True, timeout=120,
        env={**os.environ, "EXOASSIST_PYTHON": sys.executable},
    )
    assert proc.returncode == 0, f"gen-types failed:\n{proc.stderr}"
    fresh = (tmp_path / "wire.ts").read_text()
    committed = COMMITTED.read_text()
    if fresh != committed:
        diff = "".join(difflib.unified_diff(committed.splitlines(True), fresh.splitlines(True),
                                            "committed wire.ts", "regenerated wire.ts", n=2))
        pytest.fail("frontend/src/generated/wire.ts is stale; run `cd frontend && npm run gen-types`\n" + diff[:4000])


def test_generated_types_cover_every_wire_model() -> None:
    """Each model of the schema (and the column list) is in the committed TypeScript."""
    from exoassist.service.schema import wire_json_schema
    from exoassist.sim.columns import COLUMNS

    text = COMMITTED.read_text()
    schema = wire_json_schema()
    for name in schema["$defs"]:
        assert f"export interface {name} " in text or f"export type {name} " in text, name
    assert "export const WIRE_COLUMNS = " + str(list(COLUMNS)).replace("'", '"').replace(", ", ",") in text
