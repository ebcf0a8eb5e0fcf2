"""Hostile input and faults: nothing anyone sends gives a 5xx, changes a session or stops a simulation.

* HTTP: malformed JSON and UTF-8, deep nesting, huge numbers, oversized and chunked bodies,
  path-like ids; schemathesis over the whole OpenAPI spec (no 5xx, responses match the schema,
  invalid data rejected).
* Websocket: hypothesis over client messages; malformed UTF-8 frames; connect/disconnect
  churn with no leaked tasks, listeners or memory.
* Faults: a diverging simulation stops only its own session, shown to its clients.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

import httpx
import hypothesis.strategies as st
import numpy as np
import pytest
import schemathesis
import websockets
import websockets.sync.client as wsync
from hypothesis import HealthCheck, given, settings

from _live_server import LiveServer, arun, live, next_of, recv_json, small_config
from exoassist.control.passive import PassiveController
from exoassist.service.app import create_app
from exoassist.sim import Simulation
from exoassist.sim.columns import COLUMNS

KEYS = ("controller", "trajectory", "omega", "alpha", "controller_params", "mismatch", "speed", "paused", "run")


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live(ws_msg_rate=1e5, max_sessions=8, record=True, data_dir=tmp_path_factory.mktemp("data")) as s:
        yield s


def settings_of(c: Any, sid: str = "default") -> dict[str, Any]:
    s = c.get(f"/api/sessions/{sid}").json()
    return {k: s[k] for k in KEYS}


def assert_default_untouched(c: Any, before: dict[str, Any], t_before: float) -> None:
    time.sleep(0.1)  # a few stepping ticks
    st_ = c.get("/api/sessions/default").json()
    assert {k: st_[k] for k in KEYS} == before
    assert st_["status"] == "running" and st_["t"] > t_before


HOSTILE_BODIES: list[tuple[bytes, dict[str, str]]] = [
    (b"{not json", {"content-type": "application/json"}),
    (b'{"alpha": 0.5', {"content-type": "application/json"}),
    (b'{"alpha": "\xff\xfe"}', {"content-type": "application/json"}),
    (b"\xff\xfe\xfd", {"content-type": "application/json"}),
    (b"[" * 30000 + b"]" * 30000, {"content-type": "application/json"}),
    (b'{"a":' * 10000 + b"1" + b"}" * 10000, {"content-type": "application/json"}),
    (b'{"alpha": 1e99999}', {"content-type": "application/json"}),
    (b'{"alpha": -1e99999}', {"content-type": "application/json"}),
    (b'{"alpha": NaN}', {"content-type": "application/json"}),
    (b'{"omega": ' + b"9" * 5000 + b"}", {"content-type": "application/json"}),
    (b'{"alpha": 0.5}', {"content-type": "text/plain"}),
    (b'"just a string"', {"content-type": "application/json"}),
    (b"null", {"content-type": "application/json"}),
    (b'{"alpha": 0.5, "alpha": 2}', {"content-type": "application/json"}),
    (b'{"controller_params": {"kp": {"x": [1, 2, {"y": null}]}}}', {"content-type": "application/json"}),
    (b'{"mismatch": {"../../etc/passwd": 0.1}}', {"content-type": "application/json"}),
    (json.dumps({"alpha": 0.5, "x" * 1000: 1}).encode(), {"content-type": "application/json"}),
]


@pytest.mark.parametrize(("body", "headers"), HOSTILE_BODIES)
def test_hostile_patch_bodies_get_4xx_and_change_nothing(srv: LiveServer, body: bytes, headers: dict[str, str]) -> None:
    with srv.client() as c:
        before = settings_of(c)
        t0 = c.get("/api/sessions/default").json()["t"]
        r = c.patch("/api/sessions/default", content=body, headers=headers)
        assert 400 <= r.status_code < 500, (r.status_code, r.text[:300])
        assert r.json()["message"]
        assert_default_untouched(c, before, t0)


def test_oversized_bodies_413(srv: LiveServer) -> None:
    big = b'{"alpha": 0.5, "pad": "' + b"x" * (70 * 1024) + b'"}'
    with srv.client() as c:
        before = settings_of(c)
        t0 = c.get("/api/sessions/default").json()["t"]
        r = c.patch("/api/sessions/default", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 413 and "bytes" in r.json()["message"]

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted while read
            for i in range(0, len(big), 8192):
                yield big[i:i + 8192]

        r = c.post("/api/sessions", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413
        assert_default_untouched(c, before, t0)


@pytest.mark.parametrize("sid", ["..%2F..%2Fetc%2Fpasswd", "%2e%2e", "a%00b", "x" * 300, "%ff%fe", "default%20",
                                 "DEFAULT", "default;rm -rf", "%5C..%5C", "{id}", "*"])
def test_path_like_ids_are_4xx(srv: LiveServer, sid: str) -> None:
    with srv.client() as c:
        before = settings_of(c)
        t0 = c.get("/api/sessions/default").json()["t"]
        for method, suffix in [("GET", ""), ("PATCH", ""), ("DELETE", ""), ("POST", "/reset"), ("GET", "/export.csv")]:
            r = c.request(method, f"/api/sessions/{sid}{suffix}", json={} if method == "PATCH" else None)
            assert 400 <= r.status_code < 500, (method, sid, r.status_code, r.text[:200])
        assert_default_untouched(c, before, t0)


def test_malformed_utf8_websocket_frame_closes_1007_server_fine(srv: LiveServer) -> None:
    raw = socket.create_connection(("127.0.0.1", srv.port))
    raw.sendall((f"GET /ws/sessions/default HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\nUpgrade: websocket\r\n"
                 "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    raw.settimeout(10)
    data = b""
    while b"\r\n\r\n" not in data:
        data += raw.recv(4096)
    assert data.startswith(b"HTTP/1.1 101")
    payload = b'{"type": "reset", "x": "\xff\xfe"}'
    mask = os.urandom(4)
    frame = bytes([0x81, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    raw.sendall(frame)
    t0 = time.monotonic()
    try:
        while True:
            chunk = raw.recv(1 << 20)
            if not chunk:
                break
            data = (data + chunk)[-64:]
    finally:
        raw.close()
    assert time.monotonic() - t0 < 5
    assert data.endswith(b"\x88\x02" + struct.pack("!H", 1007))  # the close frame, code 1007
    with srv.client() as c:
        assert c.get("/api/sessions/default").json()["status"] == "running"


# -------------------------------------------------------------------- schemathesis

# The spec the live server serves (built without starting anything); requests go to ``srv``.
# (schemathesis' lazy ``from_fixture`` does not work with this pytest version.)
schema = schemathesis.openapi.from_dict(create_app(small_config()).openapi())


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_openapi_fuzz_no_5xx_responses_match_schema(case: Any, srv: LiveServer) -> None:
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi import checks

    case.call_and_validate(
        base_url=srv.url,
        checks=[not_a_server_error, checks.status_code_conformance, checks.content_type_conformance,
                checks.response_schema_conformance, checks.negative_data_rejection],
    )


def test_after_the_fuzz_the_default_session_still_runs(srv: LiveServer) -> None:
    with srv.client() as c:
        c.patch("/api/sessions/default", json={"paused": False, "speed": 1.0})
        a = c.get("/api/sessions/default").json()
        time.sleep(0.3)
        b = c.get("/api/sessions/default").json()
    assert b["status"] == "running" and b["t"] > a["t"]


# -------------------------------------------------------------------- hypothesis over websocket messages

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(10**30), max_value=10**30),
                      st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
json_value = st.recursive(json_leaf, lambda inner: st.lists(inner, max_size=4)
                          | st.dictionaries(st.text(max_size=10), inner, max_size=4), max_leaves=12)
fields = st.sampled_from(["alpha", "omega", "speed", "paused", "controller", "trajectory", "controller_params",
                          "mismatch", "bogus"])
shaped = st.fixed_dictionaries(
    {"type": st.sampled_from(["patch", "reset", "step", "nope", ""])},
    optional={"data": st.dictionaries(fields, json_value, max_size=4), "token": json_value, "extra": json_value})
texts = st.one_of(
    shaped.map(json.dumps),
    json_value.map(json.dumps),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=200),
    st.sampled_from(['{"type":"patch","data":{"alpha":NaN}}', '{"type":"patch","data":{"alpha":Infinity}}',
                     "[" * 200 + "]" * 200, '{"type":"patch","data":' * 50 + "{}" + "}" * 50]),
)


@pytest.fixture(scope="module")
def fuzz_session(srv: LiveServer) -> Iterator[tuple[str, Any]]:
    with srv.client() as c:
        for st_ in c.get("/api/sessions").json():  # whatever the OpenAPI fuzz left
            if st_["id"] != "default":
                c.delete(f"/api/sessions/{st_['id']}")
        sid = c.post("/api/sessions", json={"controller": "pid" if "pid" in _names() else "none",
                                            "trajectory": "I", "alpha": 0.5}).json()["id"]
    ws = wsync.connect(srv.ws_url(sid), max_size=None, close_timeout=1)
    try:
        yield sid, ws
    finally:
        ws.close()
        with srv.client() as c:
            c.delete(f"/api/sessions/{sid}")


def _names() -> list[str]:
    from exoassist.control import controller_names

    return controller_names()


_counter = iter(range(10**9))


@given(text=texts)
@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
def test_websocket_messages_never_break_the_stream(fuzz_session: tuple[str, Any], text: str) -> None:
    _, ws = fuzz_session
    mark = f"sentinel_{next(_counter)}"
    ws.send(text)
    ws.send(json.dumps({"type": "patch", "data": {mark: 1}}))  # refused: its error ends this example's replies
    replies = []
    while True:
        m = json.loads(ws.recv(timeout=10))  # the server never closes: that would raise here
        if m["type"] == "samples":
            assert all(np.all(np.isfinite(m["data"][c])) for c in COLUMNS)
            continue
        if m["type"] == "error" and mark in m["message"]:
            break
        replies.append(m)
    for r in replies:
        if r["type"] == "state":
            assert r["data"]["status"] != "error", r
        else:
            assert r["type"] == "error" and r["message"], r


def test_after_the_websocket_fuzz_the_session_still_streams(srv: LiveServer, fuzz_session: tuple[str, Any]) -> None:
    sid, _ = fuzz_session
    with srv.client() as c:
        c.patch(f"/api/sessions/{sid}", json={"paused": False})
        c.post(f"/api/sessions/{sid}/reset")
        a = c.get(f"/api/sessions/{sid}").json()
        time.sleep(0.3)
        b = c.get(f"/api/sessions/{sid}").json()
    assert b["status"] == "running" and b["t"] > a["t"]


# -------------------------------------------------------------------- churn

def _rss_kib() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def test_connect_disconnect_churn_leaks_nothing(srv: LiveServer) -> None:
    manager = srv.app.state.manager
    hub = srv.app.state.hub

    async def tasks() -> int:
        return len(asyncio.all_tasks())

    async def one(i: int) -> None:
        ws = await websockets.connect(srv.ws_url(), close_timeout=0.5)
        if i % 3 == 0:
            await next_of(ws, "samples")
        if i % 4 == 1:
            ws.transport.abort()  # vanish without a close handshake
        else:
            await ws.close()

    async def churn(n: int) -> None:
        for i in range(0, n, 10):
            await asyncio.gather(*(one(j) for j in range(i, i + 10)))

    base = (len(hub.clients), _listeners(manager), hub.per_address.total())  # other tests' open sockets

    def settled(base_tasks: int) -> bool:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            now = (len(hub.clients), _listeners(manager), hub.per_address.total())
            if now == base and srv.call(tasks()) <= base_tasks:
                return True
            time.sleep(0.1)
        return False

    arun(churn(30))  # warm up allocations
    assert settled(10**9)
    base_tasks = srv.call(tasks())
    rss0 = _rss_kib()
    arun(churn(200))
    assert settled(base_tasks), (len(hub.clients), _listeners(manager), srv.call(tasks()), base, base_tasks)
    grown = (_rss_kib() - rss0) / 1024
    assert grown < 40, f"memory grew by {grown:.1f} MiB over 200 connections"
    with srv.client() as c:
        assert c.get("/api/sessions/default").json()["status"] == "running"


def _listeners(manager: Any) -> int:
    return sum(len(s.listeners) for s in manager._sessions.values())


# -------------------------------------------------------------------- faults

def test_diverging_simulation_stops_only_its_session(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fault injection through the real closed loop: the plant's state turns non-finite on the
    step to t = 0.3 s, so Simulation.make_step raises SimulationError (non-finite row) there.
    (A controller answering NaN does not diverge: the session's fallback replaces its command;
    see tests/test_session_faults.py.)  In-process worker."""
    real = Simulation._advance

    def diverging(self: Simulation, F_m: float) -> None:
        is_bad = getattr(self.controller, "inner", self.controller).name == "none"  # only the `bad` session
        if is_bad and (self.k + 1) * self.config.control_period >= 0.3 - 1e-9:
            self.plant.set_state(float("nan"), float("nan"))
        real(self, F_m)

    monkeypatch.setattr(Simulation, "_advance", diverging)
    other = "pid" if "pid" in _names() else "dmc"
    with live(workers=0, default_session=False) as s, s.client() as c:
        bad = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.5,
                                            "paused": True}).json()["id"]
        good = c.post("/api/sessions", json={"controller": other, "trajectory": "I", "alpha": 0.5}).json()["id"]

        async def watch() -> tuple[dict[str, Any], int]:
            n_rows = 0
            error: dict[str, Any] | None = None
            async with websockets.connect(s.ws_url(bad)) as ws:
                await next_of(ws, "state")
                async with httpx.AsyncClient(base_url=s.url) as h:
                    await h.patch(f"/api/sessions/{bad}", json={"paused": False})
                end = time.monotonic() + 10
                while time.monotonic() < end:
                    try:
                        m = await recv_json(ws, 0.3 if error else 10)
                    except TimeoutError:
                        break  # nothing more after the error
                    if m["type"] == "samples":
                        for col in COLUMNS:
                            assert np.all(np.isfinite(m["data"][col]))
                        n_rows += len(m["data"]["t"])
                    elif m["type"] == "state" and m["data"]["status"] == "error":
                        error = m["data"]
            assert error is not None
            return error, n_rows

        state, n_rows = arun(watch())
        assert "diverged" in state["error"] and "y_m=nan" in state["error"]
        assert n_rows == round(0.3 / 0.005)  # every finite sample, none after
        g0 = c.get(f"/api/sessions/{good}").json()
        time.sleep(0.3)
        g1 = c.get(f"/api/sessions/{good}").json()
        assert g1["status"] == "running" and g1["t"] > g0["t"] + 0.2
        assert c.get(f"/api/sessions/{bad}").json()["status"] == "error"
        assert c.post(f"/api/sessions/{bad}/step").status_code == 409
        r = c.post(f"/api/sessions/{bad}/reset")
        assert r.status_code == 200 and r.json()["status"] == "running" and r.json()["error"] is None


def test_a_hung_worker_is_replaced_and_its_sessions_fail_cleanly(monkeypatch: pytest.MonkeyPatch) -> None:
    """A controller that hangs (here: 3 s in one step) past worker_timeout: the worker is replaced,
    its sessions show the error, a reset brings them back."""
    real = PassiveController.make_step
    hung = {"done": False}

    def hanging(self: PassiveController, obs: Any) -> float:
        if obs.t >= 0.2 and not hung["done"]:
            hung["done"] = True
            time.sleep(3.0)
        return real(self, obs)

    monkeypatch.setattr(PassiveController, "make_step", hanging)
    with live(workers=0, default_session=False, worker_timeout=1.0) as s, s.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.5}).json()["id"]
        deadline = time.monotonic() + 10
        while (st := c.get(f"/api/sessions/{sid}").json())["status"] != "error":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert "did not answer within 1 s" in st["error"]
        time.sleep(2.5)  # the stuck step ends
        r = c.post(f"/api/sessions/{sid}/reset")
        assert r.status_code == 200 and r.json()["status"] == "running"
        time.sleep(0.4)
        assert c.get(f"/api/sessions/{sid}").json()["t"] > 0.2
