"""Fixtures of the end-to-end tests: the built page, a real `exoassist serve`, real headless Chromium.

- ``frontend_dist``: frontend/dist, built with ``npm ci`` / ``npm run build`` when missing or
  older than the sources (the tests always exercise the page of the current sources).
- ``serve``: a factory starting ``.venv/bin/exoassist serve --port <free> --viser-port <free>``
  in its own data directory, waiting for ``/api/health``; every server is stopped (by its pid)
  at the end.
- ``browser``: Debian's /usr/bin/chromium driven by Playwright (never ``playwright install``).

Skips (with the reason) only when /usr/bin/chromium, node or the playwright package is missing.
Screenshots go to out/e2e/ (git-ignored) so a person can look at them.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
FRONTEND = ROOT / "frontend"
DIST = FRONTEND / "dist"
CHROMIUM = Path("/usr/bin/chromium")
SHOTS = ROOT / "out" / "e2e"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]

def _newest_source_mtime() -> float:
    paths = [FRONTEND / "index.html", FRONTEND / "package-lock.json", FRONTEND / "vite.config.ts"]
    paths += [p for p in (FRONTEND / "src").rglob("*") if p.is_file()]
    return max(p.stat().st_mtime for p in paths)


@pytest.fixture(scope="session")
def frontend_dist() -> Path:
    """frontend/dist of the current sources."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: cannot build the page")
    index = DIST / "index.html"
    if index.is_file() and index.stat().st_mtime >= _newest_source_mtime():
        return DIST
    npm = shutil.which("npm")
    assert npm is not None
    if not (FRONTEND / "node_modules" / ".bin" / "vite").exists():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=FRONTEND, check=True, timeout=600,
                       capture_output=True)
    proc = subprocess.run([npm, "run", "build"], cwd=FRONTEND, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"npm run build failed:\n{proc.stdout}\n{proc.stderr}"
    return DIST


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    """A running `exoassist serve`."""

    port: int
    viser_port: int
    data_dir: Path
    env: dict[str, str]
    log: Path
    proc: subprocess.Popen[bytes] | None = None
    extra: list[str] = field(default_factory=list)
    client: httpx.Client | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> Server:
        exe = ROOT / ".venv" / "bin" / "exoassist"
        cmd = [str(exe) if exe.exists() else sys.executable, *([] if exe.exists() else ["-m", "exoassist.cli.main"]),
               "serve", "--port", str(self.port), "--viser-port", str(self.viser_port), "--log-level", "warning",
               *self.extra]
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"exoassist serve exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"exoassist serve did not answer /api/health within {timeout} s:\n{self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def api(self, method: str, path: str, **kw: Any) -> httpx.Response:
        """One request on a kept-alive client (a fresh httpx client costs ~20 ms: it would
        count in the latencies measured)."""
        if self.client is None:
            self.client = httpx.Client(base_url=self.url, timeout=10.0)
        return self.client.request(method, path, **kw)


@pytest.fixture(scope="module")
def serve(frontend_dist: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., Server]]:
    """Start servers: ``serve(token=None, workers=1)``; all stopped when the module ends."""
    started: list[Server] = []

    def start(token: str | None = None, workers: int = 1, port: int | None = None,
              data_dir: Path | None = None) -> Server:
        env = {k: v for k, v in os.environ.items() if not k.startswith("EXOASSIST_")}
        d = data_dir or tmp_path_factory.mktemp("data")
        env["EXOASSIST_DATA"] = str(d)
        if token is not None:
            env["EXOASSIST_TOKEN"] = token
        srv = Server(port=port or free_port(), viser_port=free_port(), data_dir=d, env=env,
                     log=d / "serve.log", extra=["--workers", str(workers)])
        started.append(srv)
        return srv.start()

    yield start
    for srv in started:
        srv.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Headless Debian chromium, per module: playwright's sync API runs an event loop in this
    thread while it lives, so it must be gone before the asyncio-based tests run."""
    missing = None if CHROMIUM.exists() else "/usr/bin/chromium missing (apt-get install -y chromium)"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing = "python playwright not installed"
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"{missing}: CI must run the browser tests")
        pytest.skip(missing)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


class PageErrors:
    """Uncaught exceptions and console errors of a page (refused connections to the absent
    viser port and 404s of optional endpoints are expected, not errors of the page)."""

    def __init__(self, page: Any) -> None:
        self.items: list[str] = []
        page.on("pageerror", lambda e: self.items.append(f"pageerror: {e}"))
        page.on("console", self._console)

    def _console(self, msg: Any) -> None:
        if msg.type != "error":
            return
        text = msg.text
        if "Failed to load resource" in text:
            return
        self.items.append(f"console: {text}")


@pytest.fixture
def new_page(browser: Any) -> Iterator[Callable[..., tuple[Any, PageErrors]]]:
    contexts: list[Any] = []

    def make(width: int = 1280, height: int = 800, viewer: bool = False, **kw: Any) -> tuple[Any, PageErrors]:
        """A page in a fresh context (its own sessionStorage: a new tab). ``viewer=False`` hides
        the embedded viser view, as the page's Hide button does: headless Chromium renders its
        WebGL in software, in the page's own renderer process."""
        ctx = browser.new_context(viewport={"width": width, "height": height}, **kw)
        if not viewer:
            ctx.add_init_script("localStorage.setItem('exoassist.viewer', 'off')")
        contexts.append(ctx)
        page = ctx.new_page()
        page.set_default_timeout(15_000)
        return page, PageErrors(page)

    yield make
    for c in contexts:
        c.close()


@pytest.fixture(scope="session")
def shot() -> Callable[..., Path]:
    """``shot(page, name)`` saves out/e2e/<name>.png and returns its path."""

    def take(page: Any, name: str, full_page: bool = False) -> Path:
        SHOTS.mkdir(parents=True, exist_ok=True)
        path = SHOTS / f"{name}.png"
        page.screenshot(path=str(path), full_page=full_page)
        return path

    return take
