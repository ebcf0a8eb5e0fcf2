# exoassist: two commands do everything.
#   make run   set up (.venv, frontend build) and run the dashboard on http://127.0.0.1:8000
#   make test  set up (.venv, frontend build, Debian chromium) and run lint, types and the tests
# Both create or reuse .venv in the repository root (.venv/bin/exoassist).

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000
VISER_PORT ?= 8080
CHROMIUM ?= /usr/bin/chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup frontend run test lint typecheck pytest examples bench reproduce lock chromium clean

setup: $(VENV)/.installed

$(VENV)/.installed: requirements.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
	@touch $@

frontend: frontend/dist/index.html

frontend/dist/index.html: frontend/package.json frontend/package-lock.json $(wildcard frontend/*.ts frontend/tsconfig*.json) $(shell find frontend/src frontend/scripts frontend/index.html -type f 2>/dev/null)
	cd frontend && npm ci --no-audit --no-fund --loglevel=error && npm run build

chromium:
	@test -x $(CHROMIUM) || { $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq chromium; }

run: setup frontend
	$(BIN)/exoassist serve --host $(HOST) --port $(PORT) --viser-port $(VISER_PORT)

lint: setup
	$(BIN)/ruff check backend tests examples benchmarks
	$(BIN)/mypy

test: setup frontend chromium lint
	$(BIN)/python -m pytest -q

examples: setup
	@for f in examples/[0-9]*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

bench: setup
	$(BIN)/exoassist bench

reproduce: setup
	$(BIN)/exoassist reproduce --out out/reproduce

# Regenerate the Python lock file from pyproject.toml (needs uv: pip install uv).
lock:
	$(BIN)/uv pip compile pyproject.toml --extra test --python-version 3.11 --quiet -o requirements.lock

clean:
	rm -rf frontend/dist out .pytest_cache .mypy_cache .ruff_cache
