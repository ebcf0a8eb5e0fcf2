"""The viser 3D view: the arm and its SEA linkage, with controls that drive the same sessions
as the page and the API.

``exoassist serve`` calls :func:`start_viewer` once; it serves viser on its own port and a
ticker thread follows the sessions at most ``rate`` times a second (30 Hz by default, viser
batches at 60 Hz): the scene nodes are created once (:class:`~.viewer3d_scene.LinkageScene`)
and each tick only moves them.

Which session a viewer sees
    Every browser tab (viser client) has its own GUI with a **session** dropdown; it starts on
    ``default`` (the lab demo), or on the session named by an ``exoassist_session`` cookie if
    the page set one.  ``default`` is drawn once in viser's shared (server-scoped) scene, so 60
    viewers of it cost one set of updates; a client that picks another session gets its own
    client-scoped copy of the nodes, which shadows the shared one for that client only.

Who may change anything
    With no token configured anyone may.  With a token (``EXOASSIST_TOKEN``) the controls are
    read-only (disabled, and refused on the server: a client can send GUI updates for disabled
    inputs) until that client gives the token, either

    * typed into the **Token** field of the viser panel (viser 1.1.1 has no masked text input:
      the field is cleared as soon as it is checked, right or wrong), or
    * taken from the page: an ``exoassist_token`` cookie sent with the viser websocket
      handshake.  Cookies are scoped by host, not port, so the page on ``--port`` can hand the
      token to the viewer on ``--viser-port`` by setting
      ``document.cookie = "exoassist_token=<token>; path=/; SameSite=Strict"``.

    Tokens are compared in constant time (:func:`hmac.compare_digest`); after a wrong token the
    client must wait :data:`RETRY_DELAY` seconds before the next one is even compared.  A
    websocket whose ``Origin`` is not the viewer's own host is closed.

The sessions are reached only through :class:`SessionSource` (the few methods this view
needs); :func:`start_viewer` wraps the service's session manager in one.  Every change is
checked against the wire schema (:class:`~.schema.SessionPatch`) before it is sent on.
"""

from __future__ import annotations

import hmac
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from typing import Any, Protocol, runtime_checkable
from urllib.parse import urlsplit

import viser
from pydantic import ValidationError

from ..control import controller_names
from ..model.params import Parameters
from ..model.trajectory import BUILTIN_TRAJECTORIES
from .schema import SessionPatch
from .viewer3d_scene import LinkageScene

log = logging.getLogger(__name__)

DEFAULT_SESSION = "default"
#: Largest scene update rate [Hz] (viser flushes at 60 Hz; browsers draw at 60 Hz).
MAX_RATE = 60.0
#: Readout text (t, F_s, F_sr, tau_h) refresh period [s].
READOUT_PERIOD = 0.1
#: Wait [s] after a wrong token before another attempt from that client is compared.
RETRY_DELAY = 1.0
#: Cookie names the page may set for the viewer (same host, any port).
TOKEN_COOKIE = "exoassist_token"
SESSION_COOKIE = "exoassist_session"
#: Slider ranges: alpha [-] as in the schema; omega [rad/s] within the schema's (0, 20].
ALPHA_RANGE = (0.0, 1.0, 0.01)
OMEGA_RANGE = (0.1, 20.0, 0.1)


class SessionSource(Protocol):
    """What the 3D view needs from the sessions (all callable from any thread).

    ``state`` returns the flat state of ``GET /api/sessions/{id}`` (keys of
    :class:`~.schema.SessionState`) and raises ``KeyError`` for an unknown id;
    ``latest_sample`` the newest sample row as ``{column: value}`` (COLUMNS keys, plus ``run``
    if known) or None before the first; ``patch`` applies a validated change and raises
    ``ValueError`` (message naming the field) or ``KeyError``; ``params`` the true model
    parameters the session simulates (for drawing).
    """

    def session_ids(self) -> Sequence[str]: ...

    def state(self, session_id: str) -> Mapping[str, Any]: ...

    def latest_sample(self, session_id: str) -> Mapping[str, float] | None: ...

    def params(self, session_id: str) -> Parameters: ...

    def patch(self, session_id: str, changes: Mapping[str, Any]) -> Any: ...

    def reset(self, session_id: str) -> Any: ...


@runtime_checkable
class ViewerHandle(Protocol):
    """What :func:`start_viewer` returns."""

    port: int

    def stop(self) -> None: ...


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


def _handshake_headers(server: viser.ViserServer, client_id: int) -> Mapping[str, str] | None:
    ws = getattr(server, "_websock_server", None)
    conns = getattr(ws, "_live_connections", None)
    conn = conns.get(client_id) if isinstance(conns, dict) else None
    request = getattr(conn, "request", None)
    headers = getattr(request, "headers", None)
    return headers if headers is not None else None


def _close_client(server: viser.ViserServer, client_id: int, reason: str) -> None:
    ws = getattr(server, "_websock_server", None)
    conns = getattr(ws, "_live_connections", None)
    conn = conns.get(client_id) if isinstance(conns, dict) else None
    if conn is None:
        return
    import asyncio

    asyncio.run_coroutine_threadsafe(conn.close(1008, reason), server.get_event_loop())


def _cookies(headers: Mapping[str, str] | None) -> dict[str, str]:
    if not headers:
        return {}
    jar = SimpleCookie()
    try:
        jar.load(headers.get("Cookie", "") or "")
    except Exception:  # a malformed cookie header is simply ignored
        return {}
    return {k: m.value for k, m in jar.items()}


def _foreign_origin(headers: Mapping[str, str] | None) -> bool:
    """True if the handshake came from a page on another host:port than the viewer's own."""
    if not headers:
        return False
    origin = headers.get("Origin")
    if origin is None:
        return False  # not a browser (browsers always send Origin on websockets)
    host = headers.get("Host", "")
    return urlsplit(origin).netloc.lower() != host.lower()


# ----------------------------------------------------------------------------------------


@dataclass
class _ClientView:
    """One viser client: which session it watches, whether it may change it, its GUI."""

    client: viser.ClientHandle
    session_id: str
    authorized: bool
    gui: dict[str, Any] = field(default_factory=dict)
    scene: LinkageScene | None = None  # client-scoped copy when not watching DEFAULT_SESSION
    shown: dict[str, Any] = field(default_factory=dict)  # state values last written to the GUI
    last_readout: float = -math.inf
    next_attempt: float = 0.0


def _readout(state: Mapping[str, Any] | None, sample: Mapping[str, float] | None) -> str:
    if state is None:
        return "*no such session*"
    lines = [f"**{state.get('id', '?')}** - {state.get('status', '?')}"]
    if state.get("error"):
        lines.append(f"error: {state['error']}")
    if sample is None:
        lines.append("no samples yet")
    else:
        lines.append(
            f"t = {sample['t']:.3f} s  \nF_s = {sample['F_s']:.2f} N  \nF_sr = {sample['F_sr']:.2f} N  \n"
            f"tau_h = {sample['tau_h']:.3f} N m"
        )
    return "\n\n".join(lines)


class Viewer3D:
    """The viser server, its per-client GUIs and the ticker that follows the sessions."""

    def __init__(self, source: SessionSource, port: int, host: str = "127.0.0.1", token: str | None = None,
                 rate: float = 30.0) -> None:
        if not (isinstance(rate, (int, float)) and 0 < rate <= MAX_RATE):
            raise ValueError(f"rate must lie in (0, {MAX_RATE:g}] Hz, got {rate!r}")
        self.source = source
        self.token = token or None
        self.period = 1.0 / rate
        self._lock = threading.RLock()
        self._clients: dict[int, _ClientView] = {}
        self._last_sample: dict[str, tuple[Any, ...]] = {}
        self._states: dict[str, Mapping[str, Any] | None] = {}
        self._samples: dict[str, Mapping[str, float] | None] = {}
        self._ids: tuple[str, ...] = ()
        self._stop = threading.Event()
        self.ticks = 0
        self.server = viser.ViserServer(host=host, port=port, label="exoassist", verbose=False)
        self.port = int(self.server.get_port())
        self.host = host
        self.server.initial_camera.position = (1.1, 0.5, 0.1)
        self.server.initial_camera.look_at = (0.0, 0.0, -0.2)
        self.shared = LinkageScene(self.server.scene, self._params_or_default(DEFAULT_SESSION))
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._thread = threading.Thread(target=self._run, name="exoassist-viewer3d", daemon=True)
        self._thread.start()

    # -- life ------------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop the ticker and the viser server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.stop()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # the view must outlive any one bad tick
                log.exception("3D view tick failed")
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    # -- following the sessions ------------------------------------------------------------

    def _params_or_default(self, session_id: str) -> Parameters:
        try:
            return self.source.params(session_id)
        except KeyError:
            from ..model.params import load_parameters

            return load_parameters()

    def _read(self, session_id: str) -> tuple[Mapping[str, Any] | None, Mapping[str, float] | None]:
        try:
            return dict(self.source.state(session_id)), self.source.latest_sample(session_id)
        except KeyError:
            return None, None

    def tick(self, now: float | None = None) -> None:
        """Follow every watched session once: state to the GUIs, the newest sample to the scenes."""
        now = time.monotonic() if now is None else now
        ids = tuple(self.source.session_ids())
        with self._lock:
            views = list(self._clients.values())
            if ids != self._ids:
                self._ids = ids
                for v in views:
                    self._set_options(v)
            watched = {DEFAULT_SESSION} | {v.session_id for v in views}
            for sid in watched:
                state, sample = self._read(sid)
                self._states[sid], self._samples[sid] = state, sample
                if sample is not None:
                    key = (sample.get("run"), sample["t"], sample["phi"], sample["y_m"])
                    if self._last_sample.get(sid) != key:
                        self._last_sample[sid] = key
                        self._draw(sid, sample, views, now)
            for v in views:
                if v.session_id not in ids and v.session_id != DEFAULT_SESSION:
                    self._notify(v, "session gone", f"session {v.session_id!r} no longer exists; back to default")
                    self._switch(v, DEFAULT_SESSION)
                state = self._states.get(v.session_id)
                self._show_state(v, state)
                if now - v.last_readout >= READOUT_PERIOD:
                    v.last_readout = now
                    v.gui["readout"].content = _readout(state, self._samples.get(v.session_id))
        self.ticks += 1

    def _draw(self, sid: str, s: Mapping[str, float], views: list[_ClientView], now: float) -> None:
        args = (float(s["phi"]), float(s["y_m"]), float(s["F_s"]), float(s["tau_h"]))
        if not all(math.isfinite(a) for a in args):
            return  # never drawn: the service stops a diverged session before streaming it
        if sid == DEFAULT_SESSION:
            with self.server.atomic():
                self.shared.update(*args, now=now)
        for v in views:
            if v.session_id == sid and v.scene is not None:
                with v.client.atomic():
                    v.scene.update(*args, now=now)

    # -- clients ---------------------------------------------------------------------------

    def _on_connect(self, client: viser.ClientHandle) -> None:
        headers = _handshake_headers(self.server, client.client_id)
        if _foreign_origin(headers):
            log.warning("3D view: closing client %s from foreign origin %r", client.client_id,
                        (headers or {}).get("Origin"))
            _close_client(self.server, client.client_id, "foreign origin")
            return
        cookies = _cookies(headers)
        authorized = self.token is None or token_matches(cookies.get(TOKEN_COOKIE), self.token)
        wanted = cookies.get(SESSION_COOKIE, DEFAULT_SESSION)
        ids = tuple(self.source.session_ids())
        view = _ClientView(client, wanted if wanted in ids else DEFAULT_SESSION, authorized)
        with self._lock:
            self._build_gui(view, ids)
            self._clients[client.client_id] = view
            if view.session_id != DEFAULT_SESSION:
                view.session_id = DEFAULT_SESSION
                self._switch(view, wanted)
            state, _ = self._read(view.session_id)
            self._show_state(view, state)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)

    def _build_gui(self, v: _ClientView, ids: Sequence[str]) -> None:
        gui, g = v.client.gui, v.gui
        locked = not v.authorized
        with gui.add_folder("Session"):
            options = self._options(ids, v.session_id)
            g["session"] = gui.add_dropdown("session", options, initial_value=v.session_id,
                                            hint="which session this view shows (watching is open to all)")
            if self.token is not None:
                g["token"] = gui.add_text("Token", "", hint="the control token (EXOASSIST_TOKEN); cleared once checked")
            g["access"] = gui.add_markdown(self._access_text(v))
        with gui.add_folder("Controls"):
            names = list(controller_names())
            g["controller"] = gui.add_dropdown("controller", names, initial_value=names[0], disabled=locked)
            g["trajectory"] = gui.add_dropdown("trajectory", list(BUILTIN_TRAJECTORIES), disabled=locked)
            lo, hi, step = OMEGA_RANGE
            g["omega"] = gui.add_slider("omega [rad/s]", lo, hi, step, 1.0, disabled=locked,
                                        hint="Traj.I frequency (Traj.II and III ignore it)")
            lo, hi, step = ALPHA_RANGE
            g["alpha"] = gui.add_slider("alpha", lo, hi, step, 0.5, disabled=locked,
                                        hint="assistance coefficient: the SEA's share of the torque")
            g["pause"] = gui.add_button("Pause", disabled=locked)
            g["reset"] = gui.add_button("Reset", disabled=locked)
        with gui.add_folder("Live"):
            g["readout"] = gui.add_markdown("")
        g["session"].on_update(self._guard(v, "session"))
        for key in ("controller", "trajectory", "omega", "alpha"):
            g[key].on_update(self._guard(v, key))
        g["pause"].on_click(self._guard(v, "pause"))
        g["reset"].on_click(self._guard(v, "reset"))
        if "token" in g:
            g["token"].on_update(self._guard(v, "token"))

    def _access_text(self, v: _ClientView) -> str:
        if self.token is None:
            return ""
        if v.authorized:
            return "controls unlocked"
        return "read-only: enter the token (or open this view from the page after entering it there)"

    @staticmethod
    def _options(ids: Sequence[str], current: str) -> list[str]:
        out = list(ids) or [DEFAULT_SESSION]
        if current not in out:
            out.insert(0, current)
        return out

    def _set_options(self, v: _ClientView) -> None:
        options = tuple(self._options(self._ids, v.session_id))
        if tuple(v.gui["session"].options) != options:
            v.gui["session"].options = options

    def _notify(self, v: _ClientView, title: str, body: str) -> None:
        try:
            v.client.add_notification(title, body, auto_close_seconds=4.0, color="red")
        except Exception:  # a client that just left
            log.debug("notification to client %s failed", v.client.client_id, exc_info=True)

    def _show_state(self, v: _ClientView, state: Mapping[str, Any] | None) -> None:
        """Write the session's settings into the client's inputs where they differ from what
        it last showed (so a change made on the page or the API appears within one tick)."""
        if state is None:
            return
        g = v.gui
        for key in ("controller", "trajectory", "alpha", "omega"):
            val = state.get(key)
            if val is None or v.shown.get(key) == val:
                continue
            if key == "controller" and val not in g[key].options:
                g[key].options = (*g[key].options, val)
            if key in ("alpha", "omega"):
                val = float(val)
                lo, hi = (ALPHA_RANGE if key == "alpha" else OMEGA_RANGE)[:2]
                shown = min(max(val, lo), hi)
            else:
                shown = val
            v.shown[key] = val
            g[key].value = shown
        paused = bool(state.get("paused"))
        if v.shown.get("paused") != paused:
            v.shown["paused"] = paused
            g["pause"].label = "Resume" if paused else "Pause"

    def _revert(self, v: _ClientView, key: str) -> None:
        """Put an input back to the session's value after a refused change."""
        v.shown.pop(key, None)
        self._show_state(v, self._read(v.session_id)[0])

    def _switch(self, v: _ClientView, session_id: str) -> None:
        """Make ``v`` watch ``session_id`` (a client-scoped scene unless it is the default)."""
        if session_id == v.session_id:
            return
        if v.scene is not None:
            v.scene.remove()
            v.scene = None
        v.session_id = session_id
        if session_id != DEFAULT_SESSION:
            v.scene = LinkageScene(v.client.scene, self._params_or_default(session_id))
            self._last_sample.pop(session_id, None)  # draw it on the next tick
        v.shown.clear()
        self._set_options(v)
        if v.gui["session"].value != session_id:
            v.gui["session"].value = session_id
        self._show_state(v, self._read(session_id)[0])

    # -- input -----------------------------------------------------------------------------

    def _guard(self, v: _ClientView, key: str) -> Callable[[Any], None]:
        """The callback of input ``key``: only events from ``v``'s own browser count (assigning
        a value on the server also fires callbacks, with no client), and changes need the token."""

        def callback(event: Any) -> None:
            client = getattr(event, "client", None)
            if client is None or client.client_id != v.client.client_id:
                return
            with self._lock:
                if v.client.client_id not in self._clients:
                    return
                try:
                    self._handle(v, key, event.target)
                except Exception:
                    log.exception("3D view: input %s of client %s failed", key, v.client.client_id)
                    self._notify(v, "error", f"{key}: internal error, nothing changed")
                    self._revert(v, key)

        return callback

    def _handle(self, v: _ClientView, key: str, target: Any) -> None:
        if key == "session":
            wanted = str(target.value)
            if wanted in self._ids or wanted == DEFAULT_SESSION:
                self._switch(v, wanted)
            else:
                target.value = v.session_id
            return
        if key == "token":
            self._check_token(v, str(target.value))
            target.value = ""
            return
        if not v.authorized:
            self._notify(v, "read-only", f"{key}: enter the control token first; nothing changed")
            self._revert(v, key)
            return
        sid = v.session_id
        if key == "reset":
            self._call(v, key, lambda: self.source.reset(sid))
            return
        if key == "pause":
            state = self._states.get(sid) or self._read(sid)[0] or {}
            changes: dict[str, Any] = {"paused": not bool(state.get("paused"))}
        else:
            value = target.value
            changes = {key: float(value) if key in ("alpha", "omega") else value}
        try:
            checked = SessionPatch.model_validate(changes).model_dump(exclude_none=True)
        except ValidationError as exc:
            err = exc.errors()[0]
            self._notify(v, "refused", f"{key}: {err.get('msg', 'invalid value')}; nothing changed")
            self._revert(v, key)
            return
        if self._call(v, key, lambda: self.source.patch(sid, checked)):
            v.shown.update(checked)

    def _call(self, v: _ClientView, key: str, fn: Callable[[], Any]) -> bool:
        try:
            fn()
        except (ValueError, KeyError) as exc:
            self._notify(v, "refused", f"{key}: {exc}; nothing changed")
            self._revert(v, key)
            return False
        state, _ = self._read(v.session_id)
        self._states[v.session_id] = state
        self._show_state(v, state)
        return True

    def _check_token(self, v: _ClientView, given: str) -> None:
        if self.token is None or v.authorized or not given:
            return
        now = time.monotonic()
        if now < v.next_attempt:
            self._notify(v, "token", f"wait {RETRY_DELAY:g} s between attempts")
            return
        if token_matches(given, self.token):
            v.authorized = True
            for key in ("controller", "trajectory", "omega", "alpha", "pause", "reset"):
                v.gui[key].disabled = False
        else:
            v.next_attempt = now + RETRY_DELAY
            self._notify(v, "token", "wrong token; the controls stay read-only")
        v.gui["access"].content = self._access_text(v)

    # -- introspection (tests, benchmarks) -------------------------------------------------

    def client_sessions(self) -> dict[int, str]:
        """{client id: session it watches}."""
        with self._lock:
            return {cid: v.session_id for cid, v in self._clients.items()}

    def client_authorized(self, client_id: int) -> bool:
        with self._lock:
            return self._clients[client_id].authorized


def start_viewer(manager: Any, port: int, host: str, token: str | None, rate: float = 30.0) -> Viewer3D:
    """Serve the 3D view of ``manager``'s sessions on ``host:port`` (port 0 = any free port).

    ``manager`` is the service's session manager, or anything with :class:`SessionSource`'s
    methods; ``token`` None means anyone may change the sessions.  The returned handle's
    ``stop()`` ends the ticker and the viser server; ``port`` is the bound port.
    """
    source = as_source(manager)
    return Viewer3D(source, port=port, host=host, token=token, rate=rate)


def as_source(manager: Any) -> SessionSource:
    """``manager`` itself if it already offers :class:`SessionSource`'s methods."""
    needed = ("session_ids", "state", "latest_sample", "params", "patch", "reset")
    missing = [m for m in needed if not callable(getattr(manager, m, None))]
    if missing:
        raise TypeError(f"the 3D view needs a session source with {', '.join(missing)}")
    return manager  # type: ignore[no-any-return]
