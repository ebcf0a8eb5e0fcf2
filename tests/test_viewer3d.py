"""The viser 3D view: geometry of the drawn linkage, nodes created once, GUI -> session, tokens.

Every server test starts a real viser server on a free port and, where messages matter,
connects a real websocket client speaking viser's wire format (msgpack + zstd frames), the
same way the browser does.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import websockets.sync.client
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st
from viser import _messages as vm

from exoassist.model import equations as eq
from exoassist.model.params import Parameters, load_parameters
from exoassist.service.schema import SessionPatch
from exoassist.service.viewer3d import (
    DEFAULT_SESSION,
    RETRY_DELAY,
    Snapshot,
    Viewer3D,
    start_viewer,
    token_matches,
)
from exoassist.service.viewer3d_scene import LinkageLayout, LinkageScene, colormap, linkage_pose

PARAMS = load_parameters()
TOKEN = "s3cret-token"


# ---------------------------------------------------------------------------- helpers


def quat_rotate(wxyz: Sequence[float], v: Sequence[float]) -> np.ndarray:
    w, x, y, z = wxyz
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return R @ np.asarray(v, dtype=float)


def world(scene: LinkageScene, *chain: str, local: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """World position of ``local`` in the frame of the last node of ``chain`` (parent first),
    composing the poses the server holds for the nodes (what the clients are sent)."""
    p = np.asarray(local, dtype=float)
    for name in reversed(chain):
        h = scene.nodes[name]
        p = np.asarray(h.position) + quat_rotate(h.wxyz, p)
    return p


class FakeSessions:
    """An in-memory SessionSource: states as the API shows them, samples set by the test."""

    def __init__(self, ids: Sequence[str] = (DEFAULT_SESSION,)) -> None:
        self.lock = threading.Lock()
        self.states: dict[str, dict[str, Any]] = {sid: self._state(sid) for sid in ids}
        self.samples: dict[str, dict[str, float]] = {}
        self.patches: list[tuple[str, dict[str, Any]]] = []
        self.resets: list[str] = []
        self.snapshots = 0

    @staticmethod
    def _state(sid: str) -> dict[str, Any]:
        return {"id": sid, "controller": "none", "trajectory": "I", "omega": 1.0, "alpha": 0.5, "speed": 1.0,
                "paused": False, "t": 0.0, "run": 0, "status": "running", "error": None}

    def snapshot(self, watched: Any) -> Snapshot:
        with self.lock:
            self.snapshots += 1
            return Snapshot(tuple(self.states), {sid: dict(self.states[sid]) for sid in watched if sid in self.states},
                            {sid: dict(self.samples[sid]) for sid in watched if sid in self.samples and sid in self.states})

    def params(self, session_id: str) -> Parameters:
        if session_id not in self.states:
            raise KeyError(session_id)
        return PARAMS

    def patch(self, session_id: str, changes: Mapping[str, Any]) -> Mapping[str, Any]:
        checked = SessionPatch.model_validate(dict(changes)).model_dump(exclude_none=True)
        with self.lock:
            self.patches.append((session_id, dict(changes)))
            self.states[session_id].update(checked)
            return dict(self.states[session_id])

    def reset(self, session_id: str) -> None:
        with self.lock:
            self.resets.append(session_id)
            self.states[session_id]["run"] += 1

    def set_sample(self, sid: str, t: float, phi: float, y_m: float, F_s: float, tau_h: float,
                   F_sr: float = 0.0) -> None:
        with self.lock:
            self.samples[sid] = {"t": t, "phi": phi, "y_m": y_m, "F_s": F_s, "F_sr": F_sr, "tau_h": tau_h, "run": 0}


CREATE_TYPES = {c.__name__ for c in vm._CreateSceneNodeMessage.get_subclasses()}


class WsClient:
    """A viser client over a real websocket: receives and decodes every frame in a thread."""

    def __init__(self, port: int, headers: Mapping[str, str] | None = None) -> None:
        self.ws = websockets.sync.client.connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            additional_headers=dict(headers or {}), max_size=None, open_timeout=10)
        self.messages: list[tuple[float, dict[str, Any]]] = []
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._recv, daemon=True)
        self._thread.start()
        # The server registers a client at its first camera message.
        self.send(vm.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.0, 0.0, 0.0), fov=1.0, near=0.01,
                                         far=100.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0),
                                         up_direction=(0.0, 0.0, 1.0)))

    def _recv(self) -> None:
        dctx = zstandard.ZstdDecompressor()
        try:
            for raw in self.ws:
                assert isinstance(raw, bytes)
                n_inner = int.from_bytes(raw[:8], "little")
                n_comp = int.from_bytes(raw[8:16], "little")
                inner = dctx.decompress(raw[16:16 + n_comp], max_output_size=n_inner)
                frame = msgspec.msgpack.decode(inner)
                now = time.monotonic()
                with self._lock:
                    self.messages.extend((now, m) for m in frame["messages"])
        except websockets.exceptions.ConnectionClosed:
            pass
        finally:
            self.closed.set()

    def send(self, message: Any) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def snapshot(self) -> list[tuple[float, dict[str, Any]]]:
        with self._lock:
            return list(self.messages)

    def wait_for(self, pred: Any, timeout: float = 5.0, after: float = -math.inf) -> tuple[float, dict[str, Any]]:
        """The first (arrival time, message) received at or after ``after`` matching ``pred``."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            msgs = self.snapshot()
            for item in msgs[seen:]:
                if item[0] >= after and pred(item[1]):
                    return item
            seen = len(msgs)
            time.sleep(0.005)
        raise AssertionError("message not received in time")

    def gui_uuid(self, label: str, timeout: float = 5.0) -> str:
        _, m = self.wait_for(lambda m: m.get("type", "").startswith("Gui") and
                             (m.get("props") or {}).get("label") == label, timeout)
        return str(m["uuid"])

    def creates(self) -> list[str]:
        return [m["name"] for _, m in self.snapshot() if m.get("type") in CREATE_TYPES]

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=5)


def set_gui(client: WsClient, uuid: str, value: Any) -> None:
    client.send(vm.GuiUpdateMessage(uuid=uuid, updates={"value": value}))


def gui_value_after(client: WsClient, uuid: str, t0: float, timeout: float = 2.0) -> tuple[float, Any]:
    """(arrival time, value) of the first value the server sends for input ``uuid`` after ``t0``."""
    when, m = client.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid
                              and "value" in m.get("updates", {}), timeout, after=t0)
    return when, m["updates"]["value"]


def wait_until(pred: Any, timeout: float = 3.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.005)
    raise AssertionError("condition not met in time")


@pytest.fixture
def viewer_factory() -> Iterator[Any]:
    made: list[Viewer3D] = []

    def make(sessions: FakeSessions, token: str | None = None, rate: float = 60.0) -> Viewer3D:
        v = start_viewer(sessions, port=0, host="127.0.0.1", token=token, rate=rate)
        made.append(v)
        return v

    yield make
    for v in made:
        v.stop()


# ---------------------------------------------------------------------------- geometry


def test_hand_worked_lengths() -> None:
    """d_1 = 0.30, d_2 = 0.15 m: L_s(0) = 0.15, L_s(pi/3) = sqrt(0.0675), L_s(pi/2) = sqrt(0.1125), Delta L_s(pi/2) = 0."""
    lay = LinkageLayout.from_params(PARAMS)
    assert (PARAMS.d_1, PARAMS.d_2) == (0.30, 0.15)
    for phi, L in ((0.0, 0.15), (math.pi / 3, math.sqrt(0.0675)), (math.pi / 2, math.sqrt(0.1125))):
        p = linkage_pose(lay, PARAMS, phi, 0.0, 0.0, 0.0)
        assert p.L_s == pytest.approx(L, abs=1e-12)
        assert math.dist(p.base, p.attachment) == pytest.approx(L, abs=1e-12)
    assert linkage_pose(lay, PARAMS, math.pi / 2, 0.0, 0.0, 0.0).dL_s == pytest.approx(0.0, abs=1e-12)
    # phi = 0: the attachment lies on the segment joint-base, at d_2 below the joint.
    p0 = linkage_pose(lay, PARAMS, 0.0, 0.0, 0.0, 0.0)
    assert p0.attachment == pytest.approx((0.0, 0.0, -0.15))
    assert p0.base == pytest.approx((0.0, 0.0, -0.30))


@settings(max_examples=60, deadline=None)
@given(phi=st.floats(-1.5, 1.5), y_m=st.floats(-0.3, 0.1), F_s=st.floats(-2000, 2000), tau_h=st.floats(-50, 50))
def test_pose_invariants(phi: float, y_m: float, F_s: float, tau_h: float) -> None:
    lay = LinkageLayout.from_params(PARAMS)
    p = linkage_pose(lay, PARAMS, phi, y_m, F_s, tau_h)
    assert math.dist(p.joint, p.attachment) == pytest.approx(PARAMS.d_2, abs=1e-12)
    assert math.dist(p.joint, p.base) == pytest.approx(PARAMS.d_1, abs=1e-12)
    # The drawn actuator length is Eq. (8) (equations.py evaluated on floats) ...
    assert p.L_s == pytest.approx(float(eq.actuator_length(PARAMS, phi)), abs=1e-12)
    assert math.dist(p.base, p.attachment) == pytest.approx(p.L_s, abs=1e-12)
    # ... and the attachment is at L_s along the drawn direction from the base.
    tip = np.asarray(p.base) + p.L_s * np.asarray(p.direction)
    assert tip == pytest.approx(np.asarray(p.attachment), abs=1e-12)
    # Nut at nut_zero + y_m; spring compression = y_m - Delta L_s (Eq. 10's static part).
    assert p.nut == pytest.approx(lay.nut_zero + y_m)
    assert p.deflection == pytest.approx(y_m - float(eq.length_change(PARAMS, phi)), abs=1e-12)
    assert p.spring_length == pytest.approx(lay.spring_free_length - p.deflection, abs=1e-12)
    # The arrow follows the sign of F_s, the arc the sign of tau_h.
    if abs(F_s) > 1e-9:
        assert math.copysign(1, p.arrow_length) == math.copysign(1, F_s)
    if abs(tau_h) > 1e-9:
        assert math.copysign(1, p.torque_arc) == math.copysign(1, tau_h)


def test_non_finite_state_refused() -> None:
    lay = LinkageLayout.from_params(PARAMS)
    with pytest.raises(ValueError, match="non-finite"):
        linkage_pose(lay, PARAMS, float("nan"), 0.0, 0.0, 0.0)


def test_colormap_runs_blue_to_red_and_saturates() -> None:
    lo, hi = colormap(0.0), colormap(1.0)
    assert lo[2] > lo[0] and hi[0] > hi[2]  # blue at zero, red at one scale
    assert colormap(5.0) == hi and colormap(-1.0) == lo and colormap(float("nan")) == hi
    assert len({colormap(i / 100) for i in range(101)}) <= 32


# ---------------------------------------------------------------------------- scene on a server


def test_scene_poses_on_a_real_server() -> None:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = LinkageScene(server.scene, PARAMS)
        lay = scene.layout
        off = lay.plane_offset
        cases = ((0.0, -0.18, 40.0, 3.0), (-0.7, -0.12, -25.0, -8.0), (-1.047, -0.09, 120.0, 0.5))
        for k, (phi, y_m, F_s, tau_h) in enumerate(cases):
            pose = scene.update(phi, y_m, F_s, tau_h, now=float(k))  # 1 s apart: labels refresh too
            L_s = float(eq.actuator_length(PARAMS, phi))
            # The arm's attachment node, at d_2 along the arm, shifted into the actuator plane.
            att = world(scene, "arm", "attachment")
            assert att - (off, 0, 0) == pytest.approx(PARAMS.d_2 * np.array([0, math.sin(phi), -math.cos(phi)]))
            assert np.linalg.norm(att - (off, 0, 0)) == pytest.approx(PARAMS.d_2)
            # The actuator frame sits on the base pivot; L_s along its axis meets the attachment.
            base = world(scene, "sea")
            assert base == pytest.approx((off, 0.0, -PARAMS.d_1))
            assert world(scene, "sea", local=(0, 0, L_s)) == pytest.approx(att, abs=1e-9)
            # The rod ends at the attachment, the nut is at nut_zero + y_m, the spring spans nut -> seat.
            rod_tip = world(scene, "sea", "output", "rod", local=(0, 0, lay.rod_length / 2))
            assert rod_tip == pytest.approx(att, abs=1e-9)
            nut = world(scene, "sea", "carriage", "nut")
            assert np.linalg.norm(nut - base) == pytest.approx(abs(lay.nut_zero + y_m), abs=1e-9)
            spring_start = world(scene, "sea", "carriage", "spring")
            assert spring_start == pytest.approx(nut, abs=1e-12)
            spring_end = world(scene, "sea", "carriage", "spring", local=(0, 0, scene.nodes["spring"].scale[2]))
            assert spring_end == pytest.approx(world(scene, "sea", "output", "seat"), abs=1e-9)
            assert scene.nodes["spring"].scale[2] == pytest.approx(pose.spring_length)
            seat = world(scene, "sea", "output", "seat")
            assert np.linalg.norm(seat - nut) == pytest.approx(abs(pose.spring_length), abs=1e-9)
            # F_s arrow: along the actuator axis, F_s * arrow_per_newton long, coloured by |F_s|.
            pts = np.asarray(scene.nodes["force"].points, dtype=float)[0]
            assert pts[1, 2] - pts[0, 2] == pytest.approx(F_s * lay.arrow_per_newton, rel=1e-5)
            tail = world(scene, "sea", "output", local=pts[0])
            assert np.linalg.norm((tail - att)[1:]) == pytest.approx(0.0, abs=1e-9)  # beside the attachment
            assert tuple(scene.nodes["force"].colors.tolist()) == colormap(abs(F_s) / lay.force_scale)
            assert scene.nodes["torque_label"].text == f"tau_h = {tau_h:.2f} N m"
    finally:
        server.stop()


def test_updates_create_no_nodes(viewer_factory: Any) -> None:
    """A real client sees every node created once; 100 states later it has seen no new one,
    but it has seen the poses move."""
    sessions = FakeSessions()
    v = viewer_factory(sessions)
    c = WsClient(v.port)
    try:
        c.gui_uuid("alpha")
        sessions.set_sample(DEFAULT_SESSION, 0.0, 0.0, -0.18, 10.0, 1.0)
        wait_until(lambda: v.shared.pose is not None and v.shared.pose.phi == 0.0)
        time.sleep(0.1)
        before = c.creates()
        server_nodes = len(v.server.scene._handle_from_node_name)
        assert len(before) == len(set(before)) and "/exo/arm" in before and "/exo/sea/carriage/nut" in before
        for i in range(1, 101):
            sessions.set_sample(DEFAULT_SESSION, i * 0.005, -0.01 * i, -0.18 + 0.001 * i, 10.0 + i, 1.0 - 0.05 * i)
            time.sleep(0.002)
        wait_until(lambda: v.shared.pose is not None and v.shared.pose.phi == pytest.approx(-1.0))
        time.sleep(0.15)
        assert c.creates() == before
        assert len(v.server.scene._handle_from_node_name) == server_nodes
        arm_orient = [m for _, m in c.snapshot() if m.get("type") == "SetOrientationMessage" and m["name"] == "/exo/arm"]
        assert len(arm_orient) >= 2
        w, x = arm_orient[-1]["wxyz"][:2]
        assert 2 * math.atan2(x, w) == pytest.approx(-1.0, abs=1e-6)
    finally:
        c.close()


def test_scene_update_rate_is_throttled(viewer_factory: Any) -> None:
    """Samples arriving at 1 kHz are drawn at most at the viewer's rate (20 Hz here)."""
    sessions = FakeSessions()
    v = viewer_factory(sessions, rate=20.0)
    c = WsClient(v.port)
    try:
        c.gui_uuid("alpha")
        t_end = time.monotonic() + 1.0
        i = 0
        while time.monotonic() < t_end:
            i += 1
            sessions.set_sample(DEFAULT_SESSION, i * 1e-3, -0.5 * math.sin(i * 1e-3), -0.1, 5.0, 1.0)
            time.sleep(0.001)
        time.sleep(0.1)
        n = sum(1 for _, m in c.snapshot() if m.get("type") == "SetOrientationMessage" and m["name"] == "/exo/arm")
        assert i > 300  # many more samples than draws
        assert 5 <= n <= 25
    finally:
        c.close()


# ---------------------------------------------------------------------------- GUI <-> session


def test_gui_changes_patch_the_session(viewer_factory: Any) -> None:
    sessions = FakeSessions()
    v = viewer_factory(sessions)
    c = WsClient(v.port)
    try:
        set_gui(c, c.gui_uuid("alpha"), 0.3)
        wait_until(lambda: sessions.patches == [(DEFAULT_SESSION, {"alpha": 0.3})])
        set_gui(c, c.gui_uuid("trajectory"), "III")
        wait_until(lambda: sessions.patches[-1:] == [(DEFAULT_SESSION, {"trajectory": "III"})])
        set_gui(c, c.gui_uuid("omega [rad/s]"), 2.5)
        wait_until(lambda: sessions.patches[-1:] == [(DEFAULT_SESSION, {"omega": 2.5})])
        set_gui(c, c.gui_uuid("controller"), "pid")
        wait_until(lambda: sessions.patches[-1:] == [(DEFAULT_SESSION, {"controller": "pid"})])
        pause = c.gui_uuid("Pause")
        set_gui(c, pause, True)
        wait_until(lambda: sessions.patches[-1:] == [(DEFAULT_SESSION, {"paused": True})])
        # The button now reads Resume; pressing it again resumes.
        c.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == pause
                   and m["updates"].get("label") == "Resume")
        set_gui(c, pause, True)
        wait_until(lambda: sessions.patches[-1:] == [(DEFAULT_SESSION, {"paused": False})])
        set_gui(c, c.gui_uuid("Reset"), True)
        wait_until(lambda: sessions.resets == [DEFAULT_SESSION])
    finally:
        c.close()


def test_out_of_range_value_refused_and_reverted(viewer_factory: Any) -> None:
    """A client can send any value (even for a slider); the schema refuses alpha = 5."""
    sessions = FakeSessions()
    v = viewer_factory(sessions)
    c = WsClient(v.port)
    try:
        uuid = c.gui_uuid("alpha")
        t0 = time.monotonic()
        set_gui(c, uuid, 5.0)
        _, value = gui_value_after(c, uuid, t0)
        assert value == 0.5
        c.wait_for(lambda m: m.get("type") == "NotificationShowMessage" and "alpha" in m["props"]["body"])
        assert sessions.patches == [] and sessions.states[DEFAULT_SESSION]["alpha"] == 0.5
    finally:
        c.close()


def test_changes_elsewhere_show_within_100_ms(viewer_factory: Any) -> None:
    sessions = FakeSessions()
    v = viewer_factory(sessions, rate=30.0)
    c = WsClient(v.port)
    try:
        alpha, traj, pause = c.gui_uuid("alpha"), c.gui_uuid("trajectory"), c.gui_uuid("Pause")
        time.sleep(0.2)
        delays = []
        for k, value in enumerate((0.2, 0.8, 0.35)):
            t0 = time.monotonic()
            sessions.patch(DEFAULT_SESSION, {"alpha": value, "trajectory": ("II", "III", "I")[k]})
            when, got = gui_value_after(c, alpha, t0)
            assert got == pytest.approx(value)
            delays.append(when - t0)
            when, got = gui_value_after(c, traj, t0)
            assert got == ("II", "III", "I")[k]
            delays.append(when - t0)
        t0 = time.monotonic()
        sessions.patch(DEFAULT_SESSION, {"paused": True})
        when, _ = c.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == pause
                             and m["updates"].get("label") == "Resume")
        delays.append(when - t0)
        assert max(delays) < 0.1, delays
    finally:
        c.close()


def test_readout_shows_t_and_forces(viewer_factory: Any) -> None:
    sessions = FakeSessions()
    v = viewer_factory(sessions)
    c = WsClient(v.port)
    try:
        c.gui_uuid("alpha")
        sessions.set_sample(DEFAULT_SESSION, 12.345, -0.2, -0.15, 42.5, 3.25, F_sr=44.75)
        c.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and "t = 12.345 s" in
                   str(m["updates"].get("_markdown", m["updates"].get("content", ""))))
        last = [m for _, m in c.snapshot() if m.get("type") == "GuiUpdateMessage" and "t = 12.345" in str(m["updates"])][-1]
        text = str(last["updates"])
        assert "F_s = 42.50 N" in text and "F_sr = 44.75 N" in text and "tau_h = 3.250 N m" in text
    finally:
        c.close()


# ---------------------------------------------------------------------------- the token


def test_token_compare() -> None:
    assert token_matches(None, None) and token_matches("x", None)
    assert token_matches(TOKEN, TOKEN)
    assert not token_matches(None, TOKEN) and not token_matches("", TOKEN) and not token_matches(TOKEN + "x", TOKEN)
    assert not token_matches("s3cret-tokeN", TOKEN) and not token_matches("\udcff", TOKEN)


def test_without_token_controls_are_read_only(viewer_factory: Any) -> None:
    sessions = FakeSessions()
    v = viewer_factory(sessions, token=TOKEN)
    c = WsClient(v.port)
    try:
        _, m = c.wait_for(lambda m: m.get("type") == "GuiSliderMessage" and m["props"]["label"] == "alpha")
        assert m["props"]["disabled"] is True
        alpha = str(m["uuid"])
        # A client can still send the update (disabled is only drawn); the server refuses it.
        t0 = time.monotonic()
        set_gui(c, alpha, 0.9)
        set_gui(c, c.gui_uuid("Reset"), True)
        _, value = gui_value_after(c, alpha, t0)
        assert value == 0.5
        time.sleep(0.2)
        assert sessions.patches == [] and sessions.resets == []
        # A wrong token: still refused, and the next attempt is not even compared for a while.
        token_field = c.gui_uuid("Token")
        set_gui(c, token_field, "wrong")
        c.wait_for(lambda m: m.get("type") == "NotificationShowMessage" and "wrong token" in m["props"]["body"])
        set_gui(c, token_field, TOKEN)
        c.wait_for(lambda m: m.get("type") == "NotificationShowMessage" and "between attempts" in m["props"]["body"])
        cid = next(iter(v.client_sessions()))
        assert not v.client_authorized(cid)
        set_gui(c, alpha, 0.9)
        time.sleep(0.2)
        assert sessions.patches == []
        # After the retry delay the right token unlocks this client's controls.
        time.sleep(RETRY_DELAY)
        t1 = time.monotonic()
        set_gui(c, token_field, TOKEN)
        wait_until(lambda: v.client_authorized(cid))
        c.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == alpha
                   and m["updates"].get("disabled") is False)
        # The field is cleared once checked, so the token is not kept on screen.
        _, shown = gui_value_after(c, token_field, t1)
        assert shown == ""
        set_gui(c, alpha, 0.9)
        wait_until(lambda: sessions.patches == [(DEFAULT_SESSION, {"alpha": 0.9})])
        # A second viewer without the token is still read-only.
        c2 = WsClient(v.port)
        try:
            a2 = c2.gui_uuid("alpha")
            set_gui(c2, a2, 0.1)
            time.sleep(0.2)
            assert sessions.patches == [(DEFAULT_SESSION, {"alpha": 0.9})]
        finally:
            c2.close()
    finally:
        c.close()


def test_token_from_the_page_cookie(viewer_factory: Any) -> None:
    """The page hands the token over in a cookie (same host, other port), percent-encoded."""
    from urllib.parse import quote

    token = "t0k;en =%/é"
    sessions = FakeSessions()
    v = viewer_factory(sessions, token=token)
    good = WsClient(v.port, headers={"Cookie": f"theme=dark; exoassist_token={quote(token, safe='')}"})
    bad = WsClient(v.port, headers={"Cookie": "exoassist_token=nope"})
    try:
        _, m = good.wait_for(lambda m: m.get("type") == "GuiSliderMessage" and m["props"]["label"] == "alpha")
        assert m["props"]["disabled"] is False
        set_gui(good, str(m["uuid"]), 0.7)
        wait_until(lambda: sessions.patches == [(DEFAULT_SESSION, {"alpha": 0.7})])
        set_gui(bad, bad.gui_uuid("alpha"), 0.1)
        time.sleep(0.2)
        assert sessions.patches == [(DEFAULT_SESSION, {"alpha": 0.7})]
    finally:
        good.close()
        bad.close()


def test_session_from_the_page_cookie(viewer_factory: Any) -> None:
    sessions = FakeSessions((DEFAULT_SESSION, "carol"))
    v = viewer_factory(sessions)
    c = WsClient(v.port, headers={"Cookie": "exoassist_session=carol"})
    d = WsClient(v.port, headers={"Cookie": "exoassist_session=nobody"})
    try:
        c.gui_uuid("alpha")
        d.gui_uuid("alpha")
        wait_until(lambda: sorted(v.client_sessions().values()) == ["carol", DEFAULT_SESSION])
    finally:
        c.close()
        d.close()


def test_cookie_access_from_handshake_headers() -> None:
    """cookie_access: the token cookie in either form, the session percent-decoded; a missing or
    malformed Cookie header grants nothing and asks for the default session."""
    from urllib.parse import quote

    from exoassist.service.viewer3d_source import cookie_access

    assert cookie_access({"Cookie": f"exoassist_token={quote(TOKEN)}; exoassist_session=a%20b"}, TOKEN,
                         DEFAULT_SESSION) == (True, "a b")
    assert cookie_access({"Cookie": f"exoassist_token={quote('t/k=1', safe='')}"}, "t/k=1", "d") == (True, "d")
    assert cookie_access({"Cookie": "exoassist_token=nope"}, TOKEN, "d") == (False, "d")
    assert cookie_access({"Cookie": 'exoassist_token="unterminated'}, TOKEN, "d") == (False, "d")
    assert cookie_access(None, TOKEN, "d") == (False, "d")
    assert cookie_access(None, None, "d") == (True, "d")


def test_panel_starts_minimized_and_narrow(viewer_factory: Any) -> None:
    """The control panel is sent minimized (to every client, late joiners too) and narrow, so
    the linkage stays visible in the page's iframe; minimize_panel=False leaves it open."""
    v = viewer_factory(FakeSessions())
    c = WsClient(v.port)
    try:
        _, m = c.wait_for(lambda m: m.get("type") == "ThemeConfigurationMessage")
        assert m["control_width"] == "small"
        _, m = c.wait_for(lambda m: m.get("type") == "GuiSetPanelCollapsedMessage")
        assert m["uuid"] == "viser-control-panel" and m["collapsed"] is True
        c.gui_uuid("alpha")
    finally:
        c.close()
    opened = Viewer3D(FakeSessions(), port=0, minimize_panel=False)
    c = WsClient(opened.port)
    try:
        c.gui_uuid("alpha")
        time.sleep(0.1)
        assert not any(m.get("type") == "GuiSetPanelCollapsedMessage" and m.get("collapsed")
                       for _, m in c.snapshot())
    finally:
        c.close()
        opened.stop()


def test_foreign_origin_is_closed(viewer_factory: Any) -> None:
    sessions = FakeSessions()
    v = viewer_factory(sessions)
    evil = WsClient(v.port, headers={"Origin": "http://evil.example"})
    own = WsClient(v.port, headers={"Origin": f"http://127.0.0.1:{v.port}"})
    try:
        assert evil.closed.wait(5.0)
        own.gui_uuid("alpha")
        assert not own.closed.is_set()
        assert sessions.patches == []
    finally:
        evil.close()
        own.close()


# ---------------------------------------------------------------------------- sessions per client


def test_client_can_watch_its_own_session(viewer_factory: Any) -> None:
    sessions = FakeSessions((DEFAULT_SESSION, "alice"))
    v = viewer_factory(sessions)
    a = WsClient(v.port)
    b = WsClient(v.port)
    try:
        set_gui(a, a.gui_uuid("session"), "alice")
        b.gui_uuid("alpha")
        wait_until(lambda: sorted(v.client_sessions().values()) == ["alice", DEFAULT_SESSION])
        # Client a now changes alice, not default; b is untouched.
        set_gui(a, a.gui_uuid("alpha"), 0.25)
        wait_until(lambda: sessions.patches == [("alice", {"alpha": 0.25})])
        # alice's samples move a's (client-scoped) arm, not the shared one.
        sessions.set_sample(DEFAULT_SESSION, 0.0, -0.1, -0.15, 1.0, 1.0)
        sessions.set_sample("alice", 0.0, -0.9, -0.1, 1.0, 1.0)
        a.wait_for(lambda m: m.get("type") == "SetOrientationMessage" and m["name"] == "/exo/arm"
                   and 2 * math.atan2(m["wxyz"][1], m["wxyz"][0]) == pytest.approx(-0.9))
        b.wait_for(lambda m: m.get("type") == "SetOrientationMessage" and m["name"] == "/exo/arm"
                   and 2 * math.atan2(m["wxyz"][1], m["wxyz"][0]) == pytest.approx(-0.1))
        time.sleep(0.1)
        assert not any(m.get("type") == "SetOrientationMessage" and m["name"] == "/exo/arm"
                       and 2 * math.atan2(m["wxyz"][1], m["wxyz"][0]) == pytest.approx(-0.9)
                       for _, m in b.snapshot())
        # The session goes away: a is sent back to default.
        with sessions.lock:
            del sessions.states["alice"]
        wait_until(lambda: sorted(v.client_sessions().values()) == [DEFAULT_SESSION, DEFAULT_SESSION])
    finally:
        a.close()
        b.close()


def test_viewer_stops_and_frees_its_port() -> None:
    import socket

    sessions = FakeSessions()
    v = start_viewer(sessions, port=0, host="127.0.0.1", token=None)
    port = v.port
    v.stop()
    v.stop()  # idempotent
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_rate_bounds() -> None:
    with pytest.raises(ValueError, match="rate"):
        Viewer3D(FakeSessions(), port=0, rate=240.0)


# ---------------------------------------------------------------------------- the real session manager


def test_drives_the_real_session_manager() -> None:
    """The service's SessionManager (thread worker, passive controller) behind the view: the
    arm follows its samples, the alpha slider patches it, and a change made through the
    manager (what the API and the page do) reaches the slider within 100 ms."""
    import asyncio

    from exoassist.service.config import ServiceConfig
    from exoassist.service.schema import SessionCreate
    from exoassist.service.sessions import SessionManager
    from exoassist.service.viewer3d_source import ManagerSource

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()

    def on_loop(coro: Any, timeout: float = 60.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, loop).result(timeout)

    manager = SessionManager(ServiceConfig(workers=0, default_session=False))
    viewer = None
    client = None
    try:
        on_loop(manager.start())
        on_loop(manager.create(SessionCreate(controller="none", trajectory="I", alpha=0.5), sid=DEFAULT_SESSION))
        viewer = start_viewer(manager, port=0, host="127.0.0.1", token=None)
        assert isinstance(viewer.source, ManagerSource)
        client = WsClient(viewer.port)
        alpha = client.gui_uuid("alpha")
        # The arm moves with the session's samples (Traj.I starts at phi = 0 and swings negative).
        client.wait_for(lambda m: m.get("type") == "SetOrientationMessage" and m["name"] == "/exo/arm"
                               and 2 * math.atan2(m["wxyz"][1], m["wxyz"][0]) < -1e-3)
        pose = viewer.shared.pose
        assert pose is not None and -math.pi / 3 - 1e-9 <= pose.phi <= 0.0
        assert pose.L_s == pytest.approx(float(eq.actuator_length(PARAMS, pose.phi)))
        # GUI -> session.
        set_gui(client, alpha, 0.25)
        wait_until(lambda: on_loop(_get(manager, DEFAULT_SESSION)).alpha == 0.25)
        # Session (changed elsewhere) -> GUI within 100 ms.
        time.sleep(0.2)
        t0 = time.monotonic()
        on_loop(manager.patch(DEFAULT_SESSION, {"alpha": 0.75}))
        when, value = gui_value_after(client, alpha, t0)
        assert value == pytest.approx(0.75)
        assert when - t0 < 0.1, when - t0
        # exoassist serve stops the view on the manager's own loop: that must not wait for the loop.
        client.close()
        client = None

        async def stop_on_loop() -> float:
            t = time.monotonic()
            assert viewer is not None
            viewer.stop()
            return time.monotonic() - t

        assert on_loop(stop_on_loop()) < 2.0
    finally:
        if client is not None:
            client.close()
        if viewer is not None:
            viewer.stop()
        on_loop(manager.close())
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)


async def _get(manager: Any, sid: str) -> Any:
    return manager.get(sid)


# ---------------------------------------------------------------------------- a real browser

CHROMIUM = "/usr/bin/chromium"


@pytest.mark.skipif(not __import__("os").path.exists(CHROMIUM), reason="needs Debian's chromium (apt-get install chromium)")
def test_in_headless_chromium(viewer_factory: Any) -> None:
    """viser's own page in Chromium: typing alpha patches the session, a change made elsewhere
    appears in the page; with a token the slider is disabled and what is typed anyway (viser
    1.1.1 leaves a disabled slider's number box editable) is refused and put back."""
    from playwright.sync_api import sync_playwright

    sessions = FakeSessions()
    open_view = viewer_factory(sessions)
    locked_sessions = FakeSessions()
    locked_view = viewer_factory(locked_sessions, token=TOKEN)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM,
                                    args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        try:
            page = browser.new_page(viewport={"width": 800, "height": 500})

            def alpha_box() -> Any:
                label = page.locator("label", has_text="alpha").first
                label.wait_for(timeout=30000)
                return label.locator("xpath=ancestor::div[.//input[@type='text']][1]").locator("input[type=text]").first

            page.goto(f"http://127.0.0.1:{open_view.port}/")
            # The panel starts minimized (the scene stays visible in the page's small iframe);
            # its bar's expand button opens it.
            expand = page.get_by_role("button", name="Expand panel").first
            expand.wait_for(timeout=30000)
            assert not page.locator("label", has_text="alpha").first.is_visible()
            expand.click(force=True)
            box = alpha_box()
            assert box.input_value() == "0.5" and box.is_enabled()
            # force: the WebGL canvas keeps software rendering busy, so skip actionability waits.
            box.fill("0.3", force=True)
            page.keyboard.press("Enter")
            wait_until(lambda: sessions.patches == [(DEFAULT_SESSION, {"alpha": 0.3})], timeout=10)
            sessions.patch(DEFAULT_SESSION, {"alpha": 0.8})
            wait_until(lambda: box.input_value() == "0.8", timeout=10)
            page.close()
            page = browser.new_page(viewport={"width": 800, "height": 500})
            page.goto(f"http://127.0.0.1:{locked_view.port}/")
            page.get_by_role("button", name="Expand panel").first.click(force=True, timeout=30000)
            box = alpha_box()
            assert page.locator("[role=slider][aria-valuenow='0.5']").first.get_attribute("aria-disabled") == "true"
            box.fill("0.9", force=True)
            page.keyboard.press("Enter")
            page.get_by_text("enter the control token first").first.wait_for(timeout=10000)
            wait_until(lambda: box.input_value() == "0.5", timeout=10)
            assert locked_sessions.patches == []
        finally:
            browser.close()


def test_hostile_gui_input_changes_nothing(viewer_factory: Any) -> None:
    """Forged values for every input: NaN, infinities, huge numbers, wrong types, options that
    are not offered, path-like names, unknown sessions.  Nothing is patched, the view keeps
    running, and a valid change still goes through afterwards."""
    sessions = FakeSessions()
    v = viewer_factory(sessions)
    c = WsClient(v.port)
    try:
        uuids = {k: c.gui_uuid(k) for k in ("alpha", "omega [rad/s]", "controller", "trajectory", "session")}
        forged = [
            ("alpha", float("nan")), ("alpha", float("inf")), ("alpha", -1e308), ("alpha", 1.5), ("alpha", "abc"),
            ("alpha", [1, 2]), ("omega [rad/s]", 0.0), ("omega [rad/s]", 1e9), ("omega [rad/s]", float("-inf")),
            ("controller", "../../etc/passwd"), ("controller", "evil"), ("controller", 3), ("controller", "x" * 5000),
            ("trajectory", "IV"), ("trajectory", ""), ("session", "../default"), ("session", "nope"),
        ]
        for key, value in forged:
            set_gui(c, uuids[key], value)
        c.send(vm.GuiUpdateMessage(uuid=uuids["alpha"], updates={"disabled": False, "value": 0.4}))
        c.send(vm.GuiUpdateMessage(uuid="not-a-uuid", updates={"value": 0.1}))
        time.sleep(0.5)
        # The one well-formed value above (alpha 0.4, sent with a forged extra prop) is the only
        # change that may go through (viser's callbacks read the value late, so even it may be
        # overtaken by the view's own put-back); nothing else is ever sent on.
        assert [ch for _, ch in sessions.patches] in ([], [{"alpha": 0.4}])
        assert {k: sessions.states[DEFAULT_SESSION][k] for k in ("controller", "trajectory", "omega")} == \
            {"controller": "none", "trajectory": "I", "omega": 1.0}
        assert v.client_sessions() == {next(iter(v.client_sessions())): DEFAULT_SESSION}
        ticks = v.ticks
        time.sleep(0.2)
        assert v.ticks > ticks
        set_gui(c, uuids["alpha"], 0.65)
        wait_until(lambda: sessions.patches[-1:] == [(DEFAULT_SESSION, {"alpha": 0.65})])
        assert sessions.states[DEFAULT_SESSION]["alpha"] == 0.65
    finally:
        c.close()


def test_connect_disconnect_churn_leaves_nothing(viewer_factory: Any) -> None:
    sessions = FakeSessions((DEFAULT_SESSION, "bob"))
    v = viewer_factory(sessions)
    for i in range(8):
        c = WsClient(v.port)
        if i % 2:
            set_gui(c, c.gui_uuid("session"), "bob")
            wait_until(lambda: "bob" in v.client_sessions().values())
        else:
            c.gui_uuid("alpha")
        c.close()
    wait_until(lambda: v.client_sessions() == {})
    sessions.set_sample("bob", 1.0, -0.3, -0.1, 2.0, 1.0)
    ticks = v.ticks
    wait_until(lambda: v.ticks > ticks + 3)
    assert len(v.server.get_clients()) == 0


def test_manager_source_gives_up_when_closed() -> None:
    """A hop to a blocked manager loop ends as soon as the view stops (not after the timeout)."""
    import asyncio

    from exoassist.service.viewer3d_source import ManagerSource

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        class Manager:
            pass

        m = Manager()
        m.loop = loop  # type: ignore[attr-defined]
        source = ManagerSource(m, params=PARAMS, timeout=30.0)
        loop.call_soon_threadsafe(time.sleep, 1.0)  # the loop is busy for 1 s
        errors: list[BaseException] = []

        def hop() -> None:
            try:
                source.snapshot({DEFAULT_SESSION})
            except BaseException as exc:
                errors.append(exc)

        t = threading.Thread(target=hop)
        t.start()
        time.sleep(0.2)
        t0 = time.monotonic()
        source.close()
        t.join(timeout=5)
        assert time.monotonic() - t0 < 0.5
        assert len(errors) == 1 and isinstance(errors[0], ValueError) and "stopping" in str(errors[0])
        with pytest.raises(ValueError, match="stopping"):
            source.patch(DEFAULT_SESSION, {"alpha": 0.1})
        time.sleep(1.0)  # let the loop finish its busy second and drop the cancelled hop
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)
