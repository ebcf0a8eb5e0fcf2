"""Where the 3D view's data and rights come from: the sessions, and the browser's handshake.

* :class:`SessionSource` (with :class:`Snapshot`) is all the view needs from the sessions;
  :class:`ManagerSource` implements it over the service's
  :class:`~.sessions.SessionManager` through its public API only, one hop onto the manager's
  event loop per call.
* The handshake helpers read what a viser client's websocket handshake carried: its cookies
  (the page hands the control token and the session over as :data:`TOKEN_COOKIE` /
  :data:`SESSION_COOKIE`), whether its ``Origin`` is foreign, and :func:`token_matches`
  compares tokens in constant time.

This module draws nothing and builds no GUI (that is :mod:`.viewer3d`).
"""

from __future__ import annotations

import asyncio
import hmac
import math
import threading
import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from http.cookies import SimpleCookie
from typing import Any, Protocol
from urllib.parse import unquote, urlsplit

import viser

from ..model.params import Parameters, load_parameters
from ..sim.columns import COLUMNS

#: Cookie names the page may set for the viewer (cookies are scoped by host, not port).
TOKEN_COOKIE = "exoassist_token"
SESSION_COOKIE = "exoassist_session"


@dataclass(frozen=True)
class Snapshot:
    """What the view reads once per tick.

    ids: every session id; states: the flat state of ``GET /api/sessions/{id}`` (keys of
    :class:`~.schema.SessionState`) of each *watched* session that exists; samples: the newest
    sample row of each watched session as ``{column: value}`` (COLUMNS keys plus ``run``),
    absent before its first sample.
    """

    ids: tuple[str, ...]
    states: Mapping[str, Mapping[str, Any]]
    samples: Mapping[str, Mapping[str, float]]


class SessionSource(Protocol):
    """What the 3D view needs from the sessions (all called from the view's own threads).

    ``snapshot(watched)`` is called once per tick; ``patch`` applies a change already checked
    against :class:`~.schema.SessionPatch` and raises ``ValueError`` (message naming the
    field) or ``KeyError`` (no such session) when refused, nothing changed; ``reset`` starts a
    new run; ``params`` are the true model parameters the session simulates (for drawing).
    """

    def snapshot(self, watched: Collection[str]) -> Snapshot: ...

    def params(self, session_id: str) -> Parameters: ...

    def patch(self, session_id: str, changes: Mapping[str, Any]) -> Any: ...

    def reset(self, session_id: str) -> Any: ...


def token_matches(given: str | None, token: str | None) -> bool:
    """True if no token is configured, or ``given`` equals it (constant-time comparison)."""
    if token is None:
        return True
    if not given:
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogatepass"), token.encode("utf-8"))


# ----------------------------------------------------------------------------------------
# The websocket handshake.  viser 1.1.1 has no public accessor for a client's handshake
# request; we read it from its websocket server's live connections (tested in
# tests/test_viewer3d.py, so a viser upgrade that moves it fails loudly).


def handshake_headers(server: viser.ViserServer, client_id: int) -> Mapping[str, str] | None:
    """The HTTP headers of client ``client_id``'s websocket handshake (None if it is gone)."""
    ws = getattr(server, "_websock_server", None)
    conns = getattr(ws, "_live_connections", None)
    conn = conns.get(client_id) if isinstance(conns, dict) else None
    request = getattr(conn, "request", None)
    headers = getattr(request, "headers", None)
    return headers if headers is not None else None


def close_client(server: viser.ViserServer, client_id: int, reason: str) -> None:
    """Close client ``client_id``'s websocket with code 1008 (policy violation), from any thread."""
    ws = getattr(server, "_websock_server", None)
    conns = getattr(ws, "_live_connections", None)
    conn = conns.get(client_id) if isinstance(conns, dict) else None
    if conn is None:
        return
    asyncio.run_coroutine_threadsafe(conn.close(1008, reason), server.get_event_loop())


def cookies(headers: Mapping[str, str] | None) -> dict[str, str]:
    """{name: value} of the handshake's ``Cookie`` header ({} if absent or malformed)."""
    if not headers:
        return {}
    jar = SimpleCookie()
    try:
        jar.load(headers.get("Cookie", "") or "")
    except Exception:  # a malformed cookie header is simply ignored
        return {}
    return {k: m.value for k, m in jar.items()}


def foreign_origin(headers: Mapping[str, str] | None) -> bool:
    """True if the handshake came from a page on another host:port than the viewer's own."""
    if not headers:
        return False
    origin = headers.get("Origin")
    if origin is None:
        return False  # not a browser (browsers always send Origin on websockets)
    host = headers.get("Host", "")
    return urlsplit(origin).netloc.lower() != host.lower()


def cookie_access(headers: Mapping[str, str] | None, token: str | None, default_session: str) -> tuple[bool, str]:
    """(may this client change sessions, which session it asks for) from its handshake cookies.

    The page may percent-encode the values (``encodeURIComponent``); either form of the token
    counts.  With no token configured every client may change sessions.
    """
    jar = cookies(headers)
    given = jar.get(TOKEN_COOKIE)
    authorized = token is None or token_matches(given, token) or (
        given is not None and token_matches(unquote(given), token))
    return authorized, unquote(jar.get(SESSION_COOKIE, default_session))


# ----------------------------------------------------------------------------------------
# The service's session manager as a SessionSource.


class ManagerSource:
    """:class:`SessionSource` over :class:`~.sessions.SessionManager` (public API only).

    The manager lives on its event loop (``manager.loop``); every call is run there with
    :func:`asyncio.run_coroutine_threadsafe` and awaited from the view's threads, one hop per
    tick.  Reading a watched session goes through ``manager.get`` (so a session watched in
    the 3D view is not idle); the session list is refreshed every ``ids_period`` seconds.
    The manager's Conflict / LimitReached / timeouts are reported as ``ValueError``.
    """

    def __init__(self, manager: Any, params: Parameters | None = None, timeout: float = 10.0,
                 ids_period: float = 0.5) -> None:
        self.manager = manager
        self._params = params if params is not None else load_parameters()
        self.timeout = timeout
        self.ids_period = ids_period
        self._ids: tuple[str, ...] = ()
        self._ids_at = -math.inf
        self._closed = threading.Event()

    def close(self) -> None:
        """Give up any wait for the manager (the viewer is stopping)."""
        self._closed.set()

    def _run(self, make: Callable[[], Any]) -> Any:
        """Run the coroutine ``make()`` on the manager's loop and wait for its result."""
        if self._closed.is_set():
            raise ValueError("the 3D view is stopping")
        loop = self.manager.loop
        if loop is None:
            raise ValueError("the session manager is not running")
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            raise RuntimeError("ManagerSource must not be called on the manager's own event loop")
        fut = asyncio.run_coroutine_threadsafe(make(), loop)
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                return fut.result(0.05)
            except TimeoutError:
                if self._closed.is_set() or time.monotonic() >= deadline:
                    fut.cancel()
                    why = "the 3D view is stopping" if self._closed.is_set() else \
                        f"the server did not answer within {self.timeout:g} s"
                    raise ValueError(why) from None

    def snapshot(self, watched: Collection[str]) -> Snapshot:
        m = self.manager
        now = time.monotonic()
        refresh_ids = now - self._ids_at >= self.ids_period

        async def snap() -> Snapshot:
            ids = tuple(st.id for st in m.list()) if refresh_ids else self._ids
            states: dict[str, Mapping[str, Any]] = {}
            samples: dict[str, Mapping[str, float]] = {}
            for sid in watched:
                if sid not in m:
                    continue
                states[sid] = m.get(sid).model_dump()
                buf = m.buffer(sid)
                if buf.end > buf.start:
                    row = buf.read(buf.end - 1, buf.end)[0]
                    sample = {c: float(x) for c, x in zip(COLUMNS, row, strict=True)}
                    sample["run"] = float(buf.run)
                    samples[sid] = sample
            return Snapshot(ids, states, samples)

        out: Snapshot = self._run(snap)
        if refresh_ids:
            self._ids, self._ids_at = out.ids, now
        # A watched session that exists but is newer than the cached list: list it at once.
        missing = [sid for sid in out.states if sid not in out.ids]
        if missing:
            out = Snapshot((*out.ids, *missing), out.states, out.samples)
            self._ids = out.ids
        return out

    def params(self, session_id: str) -> Parameters:
        """Every session simulates the service's one parameter file."""
        return self._params

    def patch(self, session_id: str, changes: Mapping[str, Any]) -> Any:
        try:
            return self._run(lambda: self.manager.patch(session_id, dict(changes)))
        except (ValueError, KeyError):
            raise
        except RuntimeError as exc:  # Conflict, LimitReached
            raise ValueError(str(exc)) from None

    def reset(self, session_id: str) -> Any:
        try:
            return self._run(lambda: self.manager.reset(session_id))
        except (ValueError, KeyError):
            raise
        except RuntimeError as exc:
            raise ValueError(str(exc)) from None


def is_source(obj: Any) -> bool:
    """True if ``obj`` has the :class:`SessionSource` methods (else it is taken for a manager)."""
    return all(callable(getattr(obj, m, None)) for m in ("snapshot", "params", "patch", "reset"))
