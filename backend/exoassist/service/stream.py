"""The websocket stream of one session: ``WS /ws/sessions/{id}``.

Server -> client (JSON text): ``{"type": "state", "data": SessionState}`` first and whenever
settings, status or run change; ``{"type": "samples", "run": r, "k0": k, "data": {column:
[...]}}`` with every column of ``exoassist simulate``; ``{"type": "error", "message": ...}``
for a refused client message.  Client -> server: ``patch`` / ``reset`` / ``step`` messages
(:data:`~exoassist.service.schema.ClientMessage`).

Every sample reaches every client exactly once and in order.  A client joining late first
gets the run's backlog (the last ``backlog`` s, in messages of at most ``max_batch_rows``
rows), then contiguous batches, one per stepping tick (>= 30 Hz).  Each client reads the
session's ring buffer with its own cursor (no per-client queue): a slow client gets larger
batches; one that falls beyond the buffer, or cannot take a message for ``send_timeout``
s, is disconnected with a close reason.  A run change (reset) starts the client on the new
run at k = 0 after it has read the old run to its end.

Client messages beyond ``ws_msg_rate`` a second are refused (an error reply, nothing done).
Close codes: 1008 policy (fell behind, too slow), 1009 message too big,
1001 server shutting down, 4404 no such session (or deleted), 4429 too many connections from
this address.  A handshake from a foreign Origin is refused (HTTP 403).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections import OrderedDict, deque
from typing import Any

import numpy as np
from fastapi import WebSocket, WebSocketDisconnect
from numpy.typing import NDArray
from pydantic import ValidationError
from starlette.websockets import WebSocketState

from ..sim.columns import COLUMNS
from .auth import bearer_token, origin_allowed, token_matches
from .buffer import FellBehind, RunBuffer
from .config import ServiceConfig
from .limits import PerAddress, RateLimit, client_address
from .schema import CLIENT_MESSAGE, PatchMessage, ResetMessage, SessionState
from .sessions import Conflict, SessionManager, SessionNotFound, SettingsError

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

#: Most JSON nesting accepted in a client message (the schema needs 3).
MAX_DEPTH = 8


try:  # a C JSON encoder for numpy arrays, ~15x faster than json.dumps here (optional)
    import orjson
except ImportError:  # pragma: no cover - depends on the environment
    orjson = None  # type: ignore[assignment]


def encode_samples(run: int, k0: int, rows: FloatArray) -> str:
    """One samples message; ValueError if a value is not finite (nothing non-finite is ever sent)."""
    if not np.all(np.isfinite(rows)):
        raise ValueError("refusing to send a non-finite sample")
    if orjson is not None:
        data = dict(zip(COLUMNS, np.ascontiguousarray(rows.T, dtype=np.float64), strict=True))
        text: str = orjson.dumps({"type": "samples", "run": int(run), "k0": int(k0), "data": data},
                                 option=orjson.OPT_SERIALIZE_NUMPY).decode()
        return text
    cols = ",".join(f'"{c}":{json.dumps(rows[:, i].tolist(), allow_nan=False)}' for i, c in enumerate(COLUMNS))
    return f'{{"type":"samples","run":{int(run)},"k0":{int(k0)},"data":{{{cols}}}}}'


def encode_state(state: SessionState) -> str:
    return '{"type":"state","data":' + state.model_dump_json() + "}"


def encode_error(message: str) -> str:
    return json.dumps({"type": "error", "message": message[:2000]})


class EncodedCache:
    """Recently encoded batches, shared by every client of every session (most clients of
    one session read the same range at the same moment)."""

    def __init__(self, size: int = 512) -> None:
        self.size = size
        self._d: OrderedDict[tuple[str, int, int, int], str] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, sid: str, buf: RunBuffer, k0: int, k1: int) -> str:
        key = (sid, buf.run, k0, k1)
        text = self._d.get(key)
        if text is not None:
            self._d.move_to_end(key)
            self.hits += 1
            return text
        self.misses += 1
        text = encode_samples(buf.run, k0, buf.read(k0, k1))
        self._d[key] = text
        if len(self._d) > self.size:
            self._d.popitem(last=False)
        return text


#: Most JSON objects and arrays in one client message (a valid one has a handful).
MAX_CONTAINERS = 256


def _depth(value: Any, level: int = 1) -> int:
    """Nesting depth of a parsed JSON value (containers are few: see MAX_CONTAINERS)."""
    if isinstance(value, dict):
        return max((_depth(v, level + 1) for v in value.values()), default=level)
    if isinstance(value, list):
        return max((_depth(v, level + 1) for v in value), default=level)
    return level - 1


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def parse_client_message(text: str) -> PatchMessage | ResetMessage | Any:
    """Validate one client message; ValueError with a clear reason."""
    # Cheap bounds first (C-speed counts), so no message costs more than a quick parse.
    if text.count("{") + text.count("[") > MAX_CONTAINERS:
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH} levels or with more than {MAX_CONTAINERS} "
                         "objects and arrays")
    try:
        raw = json.loads(text, parse_constant=_no_constants)
    except RecursionError:
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH} levels") from None
    except ValueError as exc:
        raise ValueError(f"malformed JSON: {exc}") from None
    if _depth(raw) > MAX_DEPTH:
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH} levels")
    try:
        return CLIENT_MESSAGE.validate_python(raw)
    except ValidationError as exc:
        raise ValueError(validation_message(exc)) from None


def validation_message(exc: ValidationError) -> str:
    parts = []
    for e in exc.errors(include_url=False, include_input=False)[:5]:
        path = list(e["loc"])
        if path and path[0] in ("patch", "reset", "step"):  # the union's tag, not a field
            path = path[1:]
        loc = ".".join(str(x) for x in path) or "message"
        parts.append(f"{loc}: {e['msg']}")
    return "; ".join(parts)


class Hub:
    """Every open stream of this server (for limits and shutdown) and the shared encoders."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.per_address = PerAddress(config.max_conn_per_ip)
        self.cache = EncodedCache()
        self.clients: set[StreamClient] = set()
        self._state: tuple[SessionState | None, str] = (None, "")

    def encode_state(self, state: SessionState) -> str:
        """The state message, encoded once for every client that gets this same state."""
        last, text = self._state
        if last is not state:
            text = encode_state(state)
            self._state = (state, text)
        return text

    async def close_all(self, code: int = 1001, reason: str = "server shutting down") -> None:
        for c in list(self.clients):
            c.request_close(code, reason)
        for c in list(self.clients):
            if c.writer is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(asyncio.shield(c.writer), 2.0)


class StreamClient:
    """One websocket watching one session (a :class:`~exoassist.service.sessions.Listener`)."""

    def __init__(self, ws: WebSocket, manager: SessionManager, sid: str, hub: Hub) -> None:
        self.ws = ws
        self.manager = manager
        self.sid = sid
        self.hub = hub
        self.config = hub.config
        self.wake = asyncio.Event()
        self.state: SessionState | None = None
        self.errors: deque[str] = deque(maxlen=16)
        self.close_with: tuple[int, str] | None = None
        self.buf = manager.buffer(sid)
        self.k = self.buf.start
        self.writer: asyncio.Task[None] | None = None
        self.sent_batches = 0

    # Listener
    def on_samples(self, session_id: str, buffer: RunBuffer) -> None:
        self.wake.set()

    def on_state(self, state: SessionState) -> None:
        self.state = state
        if state.error == "session deleted":
            self.request_close(4404, "session deleted")
        self.wake.set()

    def request_close(self, code: int, reason: str) -> None:
        if self.close_with is None:
            self.close_with = (code, reason)
        self.wake.set()

    async def _send(self, text: str) -> None:
        try:
            await asyncio.wait_for(self.ws.send_text(text), self.config.send_timeout)
        except TimeoutError:
            self.close_with = (1008, f"client too slow: could not take a message for {self.config.send_timeout:g} s")
            raise

    async def write_loop(self) -> None:
        """Send state, errors and samples until closed."""
        try:
            await self._send(encode_state(self.manager.get(self.sid)))
            while self.close_with is None:
                self.wake.clear()
                if self.state is not None:
                    state, self.state = self.state, None
                    await self._send(self.hub.encode_state(state))
                while self.errors:
                    await self._send(encode_error(self.errors.popleft()))
                await self._send_samples()
                if self.close_with is None and not self.wake.is_set():
                    await self.wake.wait()
        except (WebSocketDisconnect, RuntimeError, ConnectionError, TimeoutError):
            pass
        finally:
            if self.close_with is not None:
                code, reason = self.close_with
                with contextlib.suppress(Exception):
                    if self.ws.client_state == WebSocketState.CONNECTED:
                        await self.ws.close(code=code, reason=reason)

    async def _send_samples(self) -> None:
        max_rows = self.config.max_batch_rows
        while self.close_with is None:
            try:
                current = self.manager.buffer(self.sid)
            except SessionNotFound:
                self.close_with = (4404, "session deleted")
                return
            if self.buf is not current and self.buf.closed and self.k >= self.buf.end:
                self.buf, self.k = current, current.start
            b = self.buf
            if self.k >= b.end:
                return
            if self.k < b.start:
                self.close_with = (1008, f"client fell behind: samples k < {b.start} of run {b.run} are gone "
                                         f"(more than {self.config.backlog:g} s behind); reconnect")
                return
            k1 = min(b.end, self.k + max_rows)
            try:
                text = self.hub.cache.get(self.sid, b, self.k, k1)
            except FellBehind as exc:
                self.close_with = (1008, f"client fell behind: {exc}")
                return
            except ValueError as exc:  # a non-finite sample: never sent
                self.close_with = (1011, str(exc))
                return
            await self._send(text)
            self.k = k1
            self.sent_batches += 1


async def session_stream(ws: WebSocket, sid: str) -> None:
    """The websocket endpoint."""
    app = ws.app
    config: ServiceConfig = app.state.config
    manager: SessionManager = app.state.manager
    hub: Hub = app.state.hub
    if not origin_allowed(config, ws.headers):
        await ws.close(code=1008, reason="websocket from a foreign origin refused")
        return
    addr = client_address(ws.scope)
    await ws.accept()
    if not hub.per_address.acquire(addr):
        await ws.close(code=4429, reason=f"more than {config.max_conn_per_ip} connections from {addr}")
        return
    client: StreamClient | None = None
    try:
        if sid not in manager:
            await ws.close(code=4404, reason=f"no session {sid[:64]!r}")
            return
        client = StreamClient(ws, manager, sid, hub)
        hub.clients.add(client)
        manager.subscribe(sid, client)
        client.writer = asyncio.create_task(client.write_loop(), name=f"ws-writer-{sid}")
        await _read_loop(ws, client, config, manager, sid)
    except (WebSocketDisconnect, SessionNotFound, ConnectionError, RuntimeError):  # gone, or closed under us
        pass
    finally:
        hub.per_address.release(addr)
        if client is not None:
            hub.clients.discard(client)
            manager.unsubscribe(sid, client)
            if client.writer is not None:
                client.request_close(1000, "bye")
                if not client.writer.done():
                    try:
                        await asyncio.wait_for(client.writer, 1.0)
                    except BaseException:
                        client.writer.cancel()
                        with contextlib.suppress(BaseException):
                            await client.writer


async def _read_loop(ws: WebSocket, client: StreamClient, config: ServiceConfig, manager: SessionManager,
                     sid: str) -> None:
    header_token = bearer_token(ws.headers.get("authorization"))
    rate = RateLimit(config.ws_msg_rate, max(1.0, 2 * config.ws_msg_rate))
    while client.close_with is None:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return
        text = msg.get("text")
        if text is None:
            data = msg.get("bytes") or b""
            if len(data) > config.max_ws_message:
                client.request_close(1009, f"message over {config.max_ws_message} bytes")
                return
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError:
                client.errors.append("messages must be UTF-8 JSON text")
                client.wake.set()
                continue
        if len(text) > config.max_ws_message or len(text.encode("utf-8", "surrogatepass")) > config.max_ws_message:
            client.request_close(1009, f"message over {config.max_ws_message} bytes")
            return
        error = None
        if not rate.allow():
            error = f"too many messages: at most {config.ws_msg_rate:g} a second; this one was ignored"
        else:
            try:
                m = parse_client_message(text)
            except ValueError as exc:
                error = str(exc)
            else:
                given = m.token if m.token is not None else header_token
                if not token_matches(config.token, given):
                    error = "401: this server needs the control token for changes" if given is None else "401: wrong token"
                else:
                    error = await _apply(manager, sid, m)
        if error is not None:  # at most 16 replies wait (the oldest are dropped): bounded per client
            client.errors.append(error)
            client.wake.set()


async def _apply(manager: SessionManager, sid: str, m: Any) -> str | None:
    try:
        if m.type == "patch":
            await manager.patch(sid, m.data)
        elif m.type == "reset":
            await manager.reset(sid)
        elif m.type == "step":
            await manager.step(sid)
    except SettingsError as exc:
        return f"{exc.field}: {exc.message}"
    except Conflict as exc:
        return str(exc)
    except SessionNotFound as exc:
        return str(exc)
    return None
