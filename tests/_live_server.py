"""A real uvicorn server of the exoassist service on a free loopback port, for the service tests.

The server runs in a background thread of the test process (its own event loop); the tests
talk to it over real sockets (httpx, the ``websockets`` client).
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import uvicorn

from exoassist.service.app import create_app
from exoassist.service.config import ServiceConfig


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """``with LiveServer(config) as srv:`` -> srv.url, srv.ws_url(id), srv.app, srv.call(coro)."""

    def __init__(self, config: ServiceConfig, *, record: bool = False, frontend_dir: Path | None = None) -> None:
        self.config = config
        self.port = free_port()
        self.app = create_app(config, record=record, frontend_dir=frontend_dir)
        self.server = uvicorn.Server(uvicorn.Config(
            self.app, host="127.0.0.1", port=self.port, log_level="warning", ws="websockets-sansio",
            ws_max_size=config.max_ws_message, lifespan="on", timeout_graceful_shutdown=3))
        self.thread = threading.Thread(target=self.server.run, name=f"uvicorn-{self.port}", daemon=True)
        self.loop: asyncio.AbstractEventLoop | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def ws_url(self, sid: str = "default") -> str:
        return f"ws://127.0.0.1:{self.port}/ws/sessions/{sid}"

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the test server did not start")
            time.sleep(0.02)
        self.loop = self.app.state.manager.loop
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(30)

    def call(self, coro: Any, timeout: float = 30.0) -> Any:
        """Run a coroutine on the server's loop (to inspect the manager)."""
        assert self.loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def client(self, **kw: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kw)


def small_config(**kw: Any) -> ServiceConfig:
    """Small, quick settings for tests (one worker process, no recording, no warm-up)."""
    base: dict[str, Any] = {"workers": 1, "data_dir": None, "warmup": False, "max_sessions": 16}
    base.update(kw)
    return ServiceConfig(**base)


@contextmanager
def live(**kw: Any) -> Iterator[LiveServer]:
    record = bool(kw.pop("record", False))
    with LiveServer(small_config(**kw), record=record) as srv:
        yield srv


def arun(coro: Any) -> Any:
    """``asyncio.run(coro)`` in a thread of its own, so it works even when the calling thread
    already runs an event loop (e.g. Playwright's sync API, left running by other tests)."""
    with ThreadPoolExecutor(max_workers=1) as ex:
        return ex.submit(asyncio.run, coro).result()


async def recv_json(ws: Any, timeout: float = 10.0) -> dict[str, Any]:
    msg: dict[str, Any] = json.loads(await asyncio.wait_for(ws.recv(), timeout))
    return msg


async def next_of(ws: Any, kind: str, timeout: float = 10.0) -> dict[str, Any]:
    """The next message of ``type`` kind (others skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        m = await recv_json(ws, max(0.01, deadline - time.monotonic()))
        if m["type"] == kind:
            return m
