"""Bounds on what one client can make the server hold: body sizes, connections, message rates.

:class:`LimitsMiddleware` (pure ASGI, outermost) refuses an HTTP body over ``max_body``
bytes with 413 (checked on Content-Length and while reading, so a lying or chunked client is
caught too), bounds in-flight HTTP requests per client address (429), and refuses changes
without the control token (401) before anything reads the body.  Websocket limits live in
:mod:`exoassist.service.stream` with :class:`PerAddress` and :class:`RateLimit`.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .auth import check_request
from .config import ServiceConfig


class PerAddress:
    """Counts open things per client address; ``acquire`` refuses beyond ``limit``."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._n: defaultdict[str, int] = defaultdict(int)

    def acquire(self, addr: str) -> bool:
        if self._n[addr] >= self.limit:
            return False
        self._n[addr] += 1
        return True

    def release(self, addr: str) -> None:
        n = self._n.get(addr, 0) - 1
        if n <= 0:
            self._n.pop(addr, None)
        else:
            self._n[addr] = n

    def count(self, addr: str) -> int:
        return self._n.get(addr, 0)

    def total(self) -> int:
        return sum(self._n.values())


class RateLimit:
    """A token bucket: ``rate`` events a second on average, bursts of ``burst``."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self._tokens = burst
        self._t = time.monotonic()

    def allow(self) -> bool:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
        self._t = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


def client_address(scope: Scope) -> str:
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


async def send_error(send: Send, status: int, message: str, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"message": message, "detail": message}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


class LimitsMiddleware:
    """Body size, per-address concurrency and the control token, before the app sees a request."""

    def __init__(self, app: ASGIApp, config: ServiceConfig) -> None:
        self.app = app
        self.config = config
        self.inflight = PerAddress(config.max_conn_per_ip)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        why = check_request(self.config, scope["method"], scope.get("path", ""), headers.get("authorization"))
        if why is not None:
            await send_error(send, 401, why, [(b"www-authenticate", b"Bearer")])
            return
        limit = self.config.max_body
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                await send_error(send, 400, "Content-Length is not a number")
                return
            if int(length) > limit:
                await send_error(send, 413, f"request body over {limit} bytes")
                return
        addr = client_address(scope)
        if not self.inflight.acquire(addr):
            await send_error(send, 429, f"more than {self.config.max_conn_per_ip} requests at once from {addr}")
            return
        try:
            if scope["method"] in ("POST", "PUT", "PATCH", "DELETE"):
                body = await self._read_body(receive, limit)
                if body is None:
                    await send_error(send, 413, f"request body over {limit} bytes")
                    return
                receive = _replay(body, receive)
            await self.app(scope, receive, send)
        finally:
            self.inflight.release(addr)

    @staticmethod
    async def _read_body(receive: Receive, limit: int) -> bytes | None:
        parts: list[bytes] = []
        size = 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                break
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > limit:
                return None
            parts.append(chunk)
            if not msg.get("more_body", False):
                break
        return b"".join(parts)


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        msg: Any = await receive()
        return msg

    return replay
