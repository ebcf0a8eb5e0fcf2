"""Set-up files that cannot run here (no Docker engine) are at least parsed and cross-checked."""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _make_run_command() -> list[str]:
    text = (ROOT / "Makefile").read_text()
    recipe = re.search(r"^run:.*\n\t(.+)$", text, re.M)
    assert recipe, "Makefile has no run target"
    words = shlex.split(recipe.group(1).replace("$(BIN)/", ""))
    return words


def _docker_cmd() -> list[str]:
    text = (ROOT / "Dockerfile").read_text()
    m = re.search(r"^CMD (\[.*\])$", text, re.M)
    assert m, "Dockerfile has no exec-form CMD"
    return list(json.loads(m.group(1)))


def test_compose_file_parses_and_exposes_the_service() -> None:
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    svc = doc["services"]["exoassist"]
    assert svc["build"] == "."
    ports = {p.split(":")[-1] for p in svc["ports"]}
    assert ports == {"8000", "8080"}
    health = svc["healthcheck"]["test"]
    assert any("/api/health" in part for part in health)
    assert "EXOASSIST_TOKEN" in svc["environment"]


def test_image_command_is_the_readme_run_command() -> None:
    """`make run` (the README's quick start) and the image run the same `exoassist serve`."""
    make_cmd = _make_run_command()
    docker_cmd = _docker_cmd()
    assert make_cmd[:2] == docker_cmd[:2] == ["exoassist", "serve"]
    flags_make = [w for w in make_cmd if w.startswith("--")]
    flags_docker = [w for w in docker_cmd if w.startswith("--")]
    assert flags_make == flags_docker == ["--host", "--port", "--viser-port"]
    docker_args = dict(zip(docker_cmd[2::2], docker_cmd[3::2], strict=True))
    assert docker_args["--port"] == "8000" and docker_args["--viser-port"] == "8080"
    readme = (ROOT / "README.md").read_text()
    assert "make run" in readme and "make test" in readme


def test_python_dependencies_are_pinned() -> None:
    lock = (ROOT / "requirements.lock").read_text().splitlines()
    reqs = [ln for ln in lock if ln and not ln.startswith(("#", " "))]
    assert reqs, "empty lock file"
    unpinned = [ln for ln in reqs if "==" not in ln]
    assert not unpinned, f"unpinned requirements: {unpinned}"
    names = {ln.split("==")[0].lower() for ln in reqs}
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in declared:
        name = re.split(r"[<>=\[ ]", dep, maxsplit=1)[0].lower()
        assert name in names, f"{name} is declared in pyproject.toml but not locked"


def test_frontend_dependencies_are_locked() -> None:
    lock = json.loads((ROOT / "frontend" / "package-lock.json").read_text())
    pkg = json.loads((ROOT / "frontend" / "package.json").read_text())
    for section in ("dependencies", "devDependencies"):
        for name, spec in pkg.get(section, {}).items():
            assert re.fullmatch(r"\d+\.\d+\.\d+", spec), f"{name} is not pinned exactly: {spec}"
            assert f"node_modules/{name}" in lock["packages"], f"{name} missing from package-lock.json"
