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
      ``document.cookie = "exoassist_token=" + encodeURIComponent(token) + "; path=/; SameSite=Strict"``
      before it loads (or reloads) the iframe, and ``exoassist_session=<id>`` likewise to open
      the view on that session.

    Tokens are compared in constant time (:func:`hmac.compare_digest`); after a wrong token the
    client must wait :data:`RETRY_DELAY` seconds before the next one is even compared.  A
    websocket whose ``Origin`` is not the viewer's own host is closed.

The panel
    viser's control panel starts narrow and minimized to its title bar (its **+** opens it):
    in the page's small iframe the linkage stays visible and the page's own controls are the
    main ones.

The sessions are reached only through :class:`~.viewer3d_source.SessionSource` (the few
methods this view needs); :func:`start_viewer` wraps the service's session manager in a
:class:`~.viewer3d_source.ManagerSource`.  The handshake (cookies, origin, token comparison)
is read by :mod:`.viewer3d_source` too; this module builds the GUI and follows the sessions.
Every change is checked against the wire schema (:class:`~.schema.SessionPatch`) before it
is sent on.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import viser
from pydantic import ValidationError

from ..control import controller_names
from ..model.params import Parameters
from ..model.trajectory import BUILTIN_TRAJECTORIES
from .schema import SessionPatch
from .viewer3d_scene import LinkageScene
from .viewer3d_source import (
    SESSION_COOKIE,
    TOKEN_COOKIE,
    ManagerSource,
    SessionSource,
    Snapshot,
    close_client,
    cookie_access,
    foreign_origin,
    handshake_headers,
    is_source,
    token_matches,
)

__all__ = [
    "DEFAULT_SESSION",
    "RETRY_DELAY",
    "SESSION_COOKIE",
    "TOKEN_COOKIE",
    "ManagerSource",
    "SessionSource",
    "Snapshot",
    "Viewer3D",
    "ViewerHandle",
    "start_viewer",
    "stop_viewer",
    "token_matches",
]

log = logging.getLogger(__name__)

DEFAULT_SESSION = "default"
#: Largest scene update rate [Hz] (viser flushes at 60 Hz; browsers draw at 60 Hz).
MAX_RATE = 60.0
#: Readout text (t, F_s, F_sr, tau_h) refresh period [s].
READOUT_PERIOD = 0.1
#: Wait [s] after a wrong token before another attempt from that client is compared.
RETRY_DELAY = 1.0
#: Slider ranges: alpha [-] as in the schema; omega [rad/s] within the schema's (0, 20].
ALPHA_RANGE = (0.0, 1.0, 0.01)
OMEGA_RANGE = (0.1, 20.0, 0.1)
#: Width of viser's control panel (its theme setting: "small", "medium" or "large").
PANEL_WIDTH: Literal["small", "medium", "large"] = "small"


@runtime_checkable
class ViewerHandle(Protocol):
    """What :func:`start_viewer` returns."""

    port: int

    def stop(self) -> None: ...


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
    """The viser server, its per-client GUIs and the ticker that follows the sessions.

    ``rate`` [Hz] bounds the scene updates; ``minimize_panel`` starts viser's control panel
    minimized to its title bar (for the page's iframe) instead of open.
    """

    def __init__(self, source: SessionSource, port: int, host: str = "127.0.0.1", token: str | None = None,
                 rate: float = 30.0, minimize_panel: bool = True) -> None:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= MAX_RATE:
            raise ValueError(f"rate must lie in (0, {MAX_RATE:g}] Hz, got {rate!r}")
        self.source = source
        self.token = token or None
        self.period = 1.0 / rate
        self._lock = threading.RLock()
        self._clients: dict[int, _ClientView] = {}
        self._drawn: dict[str, tuple[Any, ...]] = {}
        self._snap = Snapshot((), {}, {})
        self._ids: tuple[str, ...] = ()
        self._stop = threading.Event()
        self.ticks = 0
        self.server = viser.ViserServer(host=host, port=port, label="exoassist", verbose=False)
        self.port = int(self.server.get_port())
        self.host = host
        # From the arm's side (-x), a little ahead (+y) and above: the arm, then the actuator
        # plane behind it (+x), then the frame upright.
        self.server.initial_camera.position = (-0.75, 0.45, 0.05)
        self.server.initial_camera.look_at = (0.0, 0.0, -0.22)
        # In the page's iframe the scene is small and the page's own controls are the main
        # ones: the panel starts narrow and minimized to its title bar (one click opens it),
        # so the linkage stays visible.  Server-scoped, so every client (and late joiners) gets it.
        self.server.gui.configure_theme(control_width=PANEL_WIDTH, show_share_button=False)
        if minimize_panel:
            self.server.gui.main_panel.minimize()
        self.shared = LinkageScene(self.server.scene, self._params(DEFAULT_SESSION))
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
        close = getattr(self.source, "close", None)
        if callable(close):
            close()  # stop waiting for the sessions: stop() may run on the manager's own loop
        self._thread.join(timeout=5.0)
        self.server.stop()

    def _run(self) -> None:
        next_t = time.monotonic()
        last_log = -math.inf
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # the view must outlive any one bad tick (e.g. the server busy)
                if time.monotonic() - last_log >= 10.0:  # at most one report per 10 s
                    last_log = time.monotonic()
                    log.exception("3D view tick failed (reported at most every 10 s)")
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    # -- following the sessions ------------------------------------------------------------

    def _params(self, session_id: str) -> Parameters:
        try:
            return self.source.params(session_id)
        except KeyError:
            from ..model.params import load_parameters

            return load_parameters()

    def _watched(self) -> set[str]:
        with self._lock:
            return {DEFAULT_SESSION} | {v.session_id for v in self._clients.values()}

    def tick(self, now: float | None = None) -> None:
        """Follow every watched session once: settings to the GUIs, the newest sample to the scenes."""
        now = time.monotonic() if now is None else now
        snap = self.source.snapshot(self._watched())
        with self._lock:
            self._snap = snap
            views = list(self._clients.values())
            if snap.ids != self._ids:
                self._ids = snap.ids
                for v in views:
                    self._set_options(v)
            for v in views:
                if v.session_id not in snap.states and v.session_id != DEFAULT_SESSION:
                    self._notify(v, "session gone", f"session {v.session_id!r} no longer exists; back to default")
                    self._switch(v, DEFAULT_SESSION)
            for sid, sample in snap.samples.items():
                key = (sample.get("run"), sample.get("t"), sample.get("phi"), sample.get("y_m"))
                if self._drawn.get(sid) != key:
                    self._drawn[sid] = key
                    self._draw(sid, sample, views, now)
            for v in views:
                state = snap.states.get(v.session_id)
                self._show_state(v, state)
                if now - v.last_readout >= READOUT_PERIOD:
                    v.last_readout = now
                    v.gui["readout"].content = _readout(state, snap.samples.get(v.session_id))
        self.ticks += 1

    def _draw(self, sid: str, s: Mapping[str, float], views: list[_ClientView], now: float) -> None:
        try:
            args = (float(s["phi"]), float(s["y_m"]), float(s["F_s"]), float(s["tau_h"]))
        except (KeyError, TypeError, ValueError):
            return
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
        headers = handshake_headers(self.server, client.client_id)
        if foreign_origin(headers):
            log.warning("3D view: closing client %s from foreign origin %r", client.client_id,
                        (headers or {}).get("Origin"))
            close_client(self.server, client.client_id, "foreign origin")
            return
        authorized, wanted = cookie_access(headers, self.token, DEFAULT_SESSION)
        snap = self.source.snapshot({DEFAULT_SESSION, wanted})
        view = _ClientView(client, DEFAULT_SESSION, authorized)
        with self._lock:
            self._ids = snap.ids if not self._ids else self._ids
            self._build_gui(view)
            self._clients[client.client_id] = view
            if wanted != DEFAULT_SESSION and wanted in snap.states:
                self._switch(view, wanted)
            self._show_state(view, snap.states.get(view.session_id))
            view.gui["readout"].content = _readout(snap.states.get(view.session_id),
                                                   snap.samples.get(view.session_id))

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)

    def _build_gui(self, v: _ClientView) -> None:
        gui, g = v.client.gui, v.gui
        locked = not v.authorized
        with gui.add_folder("Session"):
            g["session"] = gui.add_dropdown("session", self._options(self._ids, v.session_id),
                                            initial_value=v.session_id,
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
            shown: Any = val
            if key == "controller" and val not in g[key].options:
                g[key].options = (*g[key].options, val)
            if key in ("alpha", "omega"):
                lo, hi = (ALPHA_RANGE if key == "alpha" else OMEGA_RANGE)[:2]
                shown = min(max(float(val), lo), hi)
            v.shown[key] = val
            g[key].value = shown
        paused = bool(state.get("paused"))
        if v.shown.get("paused") != paused:
            v.shown["paused"] = paused
            g["pause"].label = "Resume" if paused else "Pause"

    def _refresh(self, v: _ClientView, forget: str | None = None) -> None:
        """Re-read ``v``'s session and show it (``forget``: an input to rewrite even if unchanged,
        after a refused change left the client's value out of step)."""
        snap = self.source.snapshot({v.session_id})
        with self._lock:
            if forget is not None:
                v.shown.pop(forget, None)
            self._show_state(v, snap.states.get(v.session_id))

    def _switch(self, v: _ClientView, session_id: str) -> None:
        """Make ``v`` watch ``session_id`` (a client-scoped scene unless it is the default)."""
        if session_id == v.session_id:
            return
        if v.scene is not None:
            v.scene.remove()
            v.scene = None
        v.session_id = session_id
        if session_id != DEFAULT_SESSION:
            v.scene = LinkageScene(v.client.scene, self._params(session_id))
            self._drawn.pop(session_id, None)  # draw it on the next tick
        v.shown.clear()
        self._set_options(v)
        if v.gui["session"].value != session_id:
            v.gui["session"].value = session_id
        self._show_state(v, self._snap.states.get(session_id))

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
                self._refresh(v, forget=key)

        return callback

    def _handle(self, v: _ClientView, key: str, target: Any) -> None:
        """One input from ``v``'s browser.  The session is called without holding the view's
        lock (a controller swap may take a while; the scene keeps moving meanwhile)."""
        if key == "session":
            wanted = str(target.value)
            snap = self.source.snapshot({wanted})
            with self._lock:
                if wanted in snap.states or wanted == DEFAULT_SESSION:
                    self._snap = Snapshot(self._snap.ids, {**self._snap.states, **snap.states}, self._snap.samples)
                    self._switch(v, wanted)
                else:
                    target.value = v.session_id
            return
        if key == "token":
            with self._lock:
                self._check_token(v, str(target.value))
                target.value = ""
            return
        if not v.authorized:
            self._notify(v, "read-only", f"{key}: enter the control token first; nothing changed")
            self._refresh(v, forget=key)
            return
        sid = v.session_id
        if key == "reset":
            self._call(v, key, lambda: self.source.reset(sid))
            return
        # viser runs callbacks on a thread pool and they read the input's value when they run,
        # which may already be a later value (or one this view put back): compare with the
        # session as it is now and send only a real change.
        state = self.source.snapshot({sid}).states.get(sid, {})
        if key == "pause":
            changes: dict[str, Any] = {"paused": not bool(state.get("paused"))}
        else:
            value = target.value
            if key in ("controller", "trajectory") and value not in tuple(target.options):
                # A browser only offers the listed options; anything else was forged.
                self._notify(v, "refused", f"{key}: {str(value)[:64]!r} is not one of the options; nothing changed")
                self._refresh(v, forget=key)
                return
            changes = {key: float(value) if key in ("alpha", "omega") else value}
        try:
            checked = SessionPatch.model_validate(changes).model_dump(exclude_none=True)
        except ValidationError as exc:
            err = exc.errors()[0]
            self._notify(v, "refused", f"{key}: {err.get('msg', 'invalid value')}; nothing changed")
            self._refresh(v, forget=key)
            return
        if all(state.get(k) == val for k, val in checked.items()):
            self._refresh(v, forget=key)
            return
        self._call(v, key, lambda: self.source.patch(sid, checked))

    def _call(self, v: _ClientView, key: str, fn: Callable[[], Any]) -> bool:
        try:
            fn()
        except (ValueError, KeyError) as exc:
            self._notify(v, "refused", f"{key}: {exc}; nothing changed")
            self._refresh(v, forget=key)
            return False
        self._refresh(v)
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


_started: list[Viewer3D] = []
_started_lock = threading.Lock()


def start_viewer(manager: Any, port: int, host: str = "127.0.0.1", token: str | None = None,
                 rate: float = 30.0) -> Viewer3D:
    """Serve the 3D view of ``manager``'s sessions on ``host:port`` (port 0 = any free port).

    ``manager`` is the service's :class:`~.sessions.SessionManager` (wrapped in
    :class:`ManagerSource`) or any :class:`SessionSource`; ``token`` None means anyone may
    change the sessions.  Safe to call on the manager's event loop (nothing here waits for
    it).  The returned handle's ``stop()`` ends the ticker and the viser server; ``port`` is
    the bound port.  :func:`stop_viewer` stops every viewer started here.
    """
    if not isinstance(host, str) or not host:
        raise ValueError(f"host must be a host name or address, got {host!r}")
    source = manager if is_source(manager) else ManagerSource(manager)
    viewer = Viewer3D(source, port=port, host=host, token=token, rate=rate)
    with _started_lock:
        _started.append(viewer)
    return viewer


def stop_viewer() -> None:
    """Stop every viewer :func:`start_viewer` started (idempotent)."""
    with _started_lock:
        viewers = list(_started)
        _started.clear()
    for v in viewers:
        v.stop()
