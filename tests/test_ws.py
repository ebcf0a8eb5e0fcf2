"""The websocket stream over real sockets: contiguous samples, live changes, late and slow clients."""

from __future__ import annotations

import asyncio
import json
import socket
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import websockets

from _live_server import LiveServer, arun, live, next_of, recv_json
from exoassist.control import controller_names
from exoassist.model.numeric import evaluate_geometry
from exoassist.model.params import default_parameters
from exoassist.sim.columns import COLUMNS, INDEX

T = 0.005


@pytest.fixture(scope="module")
def srv() -> Iterator[LiveServer]:
    with live() as s:
        yield s


def run(coro: Any) -> Any:
    return arun(coro)


class Collector:
    """Checks every samples message: all columns, equal lengths, finite, contiguous k, t = k T."""

    def __init__(self) -> None:
        self.run: int | None = None
        self.k: int | None = None
        self.rows: dict[int, list[np.ndarray]] = {}
        self.arrivals: list[float] = []
        self.sizes: list[int] = []

    def add(self, m: dict[str, Any]) -> None:
        assert m["type"] == "samples"
        data = m["data"]
        assert tuple(data) == COLUMNS
        n = len(data["t"])
        assert n > 0 and all(len(v) == n for v in data.values())
        a = np.array([data[c] for c in COLUMNS], dtype=float).T
        assert np.all(np.isfinite(a))
        if m["run"] != self.run:
            assert self.run is None or m["run"] > self.run
            assert self.run is None or m["k0"] == 0, "a new run starts at k = 0"
            self.run, self.k = m["run"], m["k0"]
        assert m["k0"] == self.k, f"gap or repeat: expected k0 = {self.k}, got {m['k0']}"
        np.testing.assert_allclose(a[:, 0], (m["k0"] + np.arange(n)) * T, atol=1e-9)
        self.k = m["k0"] + n
        self.rows.setdefault(m["run"], []).append(a)
        self.arrivals.append(time.monotonic())
        self.sizes.append(n)

    def all_rows(self, run: int) -> np.ndarray:
        return np.concatenate(self.rows[run])


async def collect(url: str, seconds: float, col: Collector | None = None) -> Collector:
    col = col or Collector()
    async with websockets.connect(url) as ws:
        first = await recv_json(ws)
        assert first["type"] == "state"
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = await recv_json(ws)
            if m["type"] == "samples":
                col.add(m)
    return col


def test_stream_is_contiguous_complete_and_at_least_30_hz(srv: LiveServer) -> None:
    col = run(collect(srv.ws_url(), 2.5))
    steady = np.diff(col.arrivals[5:])
    assert steady.size > 40
    assert float(np.mean(steady)) < 1 / 30, f"mean interval {np.mean(steady):.4f} s"
    assert float(np.percentile(steady, 99)) < 0.1
    # the rows are a real closed loop: error = F_sr - F_s, tau_h = tau_req - tau_e (Eqs. 5, 6)
    rows = col.all_rows(col.run or 0)
    np.testing.assert_allclose(rows[:, INDEX["error"]], rows[:, INDEX["F_sr"]] - rows[:, INDEX["F_s"]], atol=1e-6)
    np.testing.assert_allclose(rows[:, INDEX["tau_h"]], rows[:, INDEX["tau_req"]] - rows[:, INDEX["tau_e"]],
                               atol=1e-6)


def test_late_joiner_gets_backlog_then_contiguous(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "II", "alpha": 0.4}).json()["id"]
        time.sleep(1.0)
        t_before = c.get(f"/api/sessions/{sid}").json()["t"]

        async def go() -> Collector:
            col = Collector()
            async with websockets.connect(srv.ws_url(sid)) as ws:
                assert (await recv_json(ws))["type"] == "state"
                first = await next_of(ws, "samples")
                assert first["k0"] == 0  # the run is younger than the backlog: all of it
                col.add(first)
                end = time.monotonic() + 0.5
                while time.monotonic() < end:
                    m = await recv_json(ws)
                    if m["type"] == "samples":
                        col.add(m)
            return col

        col = run(go())
        c.delete(f"/api/sessions/{sid}")
    assert col.k is not None and col.k * T >= t_before + 0.3


def test_backlog_is_the_last_60_s_at_most() -> None:
    with live(backlog=1.0) as s, s.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.4,
                                            "speed": 5.0}).json()["id"]
        time.sleep(0.8)  # ~4 s of simulation, only 1 s kept

        async def go() -> dict[str, Any]:
            async with websockets.connect(s.ws_url(sid)) as ws:
                return await next_of(ws, "samples")

        first = run(go())
        n_kept = round(1.0 / T)
        assert first["k0"] > 0 and len(first["data"]["t"]) <= n_kept
        assert first["data"]["t"][0] == pytest.approx(first["k0"] * T)


def _alpha_of_rows(rows: np.ndarray) -> np.ndarray:
    """alpha = F_sr * arm / tau_req (Eq. 13 with exact parameters), where tau_req is not small."""
    arm = evaluate_geometry(rows[:, INDEX["phi"]], default_parameters())["arm"]
    ok = np.abs(rows[:, INDEX["tau_req"]]) > 0.5
    return np.where(ok, rows[:, INDEX["F_sr"]] * arm / np.where(ok, rows[:, INDEX["tau_req"]], 1.0), np.nan)


class Reader:
    """Reads one websocket in the background, keeping (arrival time, message)."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.got: list[tuple[float, dict[str, Any]]] = []
        self.task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        try:
            async for text in self.ws:
                self.got.append((time.monotonic(), json.loads(text)))
        except websockets.ConnectionClosed:
            pass

    async def wait_for(self, pred: Any, after: float, timeout: float = 5.0) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, m in self.got:
                if t >= after and pred(m):
                    return t
            await asyncio.sleep(0.002)
        raise AssertionError("message not received")


def test_patch_shows_up_in_the_next_batch_and_reaches_every_client_fast(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.2}).json()["id"]

    async def go() -> tuple[list[dict[str, Any]], list[float], float]:
        async with websockets.connect(srv.ws_url(sid)) as ws, websockets.connect(srv.ws_url(sid)) as ws2, \
                httpx.AsyncClient(base_url=srv.url) as h:
            readers = [Reader(ws), Reader(ws2)]
            await asyncio.sleep(1.0)
            delays = []
            t_apply = 0.0
            for alpha in (0.7, 0.35, 0.9):
                t0 = time.monotonic()
                r = await h.patch(f"/api/sessions/{sid}", json={"alpha": alpha})
                assert r.status_code == 200
                t_apply = r.json()["t"]
                for rd in readers:
                    t_got = await rd.wait_for(lambda m, a=alpha: m["type"] == "state" and m["data"]["alpha"] == a, t0)
                    delays.append(t_got - t0)
                await asyncio.sleep(0.4)
            await ws.close()
            await readers[0].task
            return [m for _, m in readers[0].got], delays, t_apply

    msgs, delays, t_last = run(go())
    with srv.client() as c:
        c.delete(f"/api/sessions/{sid}")
    assert sorted(delays)[len(delays) // 2] < 0.1, f"state reached clients after {delays} s"
    col = Collector()
    for m in msgs:
        if m["type"] == "samples":
            col.add(m)
    rows = col.all_rows(col.run or 0)
    alpha = _alpha_of_rows(rows)
    t = rows[:, 0]
    after = (t >= t_last - 1e-9) & np.isfinite(alpha)
    assert after.sum() > 20
    np.testing.assert_allclose(alpha[after], 0.9, rtol=1e-6)  # every sample from state.t on
    before = (t < t_last - 1e-9) & (t >= t_last - 0.3) & np.isfinite(alpha)
    assert before.sum() > 5
    np.testing.assert_allclose(alpha[before], 0.35, rtol=1e-6)  # and none before it


def test_reset_over_websocket_starts_a_new_run_at_k0(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.2}).json()["id"]

    async def go() -> Collector:
        col = Collector()
        async with websockets.connect(srv.ws_url(sid)) as ws:
            st = await next_of(ws, "state")
            run0 = st["data"]["run"]
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                m = await recv_json(ws)
                if m["type"] == "samples":
                    col.add(m)
            await ws.send(json.dumps({"type": "reset"}))
            while True:
                m = await recv_json(ws)
                if m["type"] == "samples":
                    col.add(m)
                    if m["run"] == run0 + 1:
                        break
                assert m["type"] != "error", m
        return col

    col = run(go())
    with srv.client() as c:
        c.delete(f"/api/sessions/{sid}")
    assert len(col.rows) == 2


def test_every_controller_streams(srv: LiveServer) -> None:
    for name in controller_names():
        with srv.client() as c:
            r = c.post("/api/sessions", json={"controller": name, "trajectory": "III", "alpha": 0.5})
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
        col = run(collect(srv.ws_url(sid), 0.6))
        with srv.client() as c:
            st = c.get(f"/api/sessions/{sid}").json()
            c.delete(f"/api/sessions/{sid}")
        assert st["status"] == "running", (name, st)
        assert col.k is not None and col.k > 60, name
        F_m = col.all_rows(col.run or 0)[:, INDEX["F_m"]]
        p = default_parameters()
        assert np.all(F_m >= p.F_m_min) and np.all(F_m <= p.F_m_max)


def test_bad_client_messages_get_errors_and_change_nothing(srv: LiveServer) -> None:
    bad = [
        "not json", "{", '{"type": "patch", "data": {"alpha": NaN}}', '{"type": "patch", "data": {"alpha": 1e999}}',
        json.dumps({"type": "patch", "data": {"alpha": 3}}), json.dumps({"type": "patch", "data": {"alpha": "1"}}),
        json.dumps({"type": "patch", "data": {"zzz": 1}}), json.dumps({"type": "fly"}), json.dumps([1, 2]),
        json.dumps({"type": "reset", "extra": 1}), "[" * 5000 + "]" * 5000, json.dumps({"type": "patch"}),
        json.dumps({"type": "patch", "data": {"controller_params": {"a" * 100: 1}}}),
    ]

    async def go() -> tuple[list[str], Collector]:
        col = Collector()
        errors = []
        async with websockets.connect(srv.ws_url()) as ws:
            await next_of(ws, "state")
            for text in bad:
                await ws.send(text)
            await ws.send(b"\xff\xfe binary")
            while len(errors) < len(bad) + 1:
                m = await recv_json(ws)
                if m["type"] == "error":
                    errors.append(m["message"])
                elif m["type"] == "samples":
                    col.add(m)
                else:
                    assert m["type"] == "state" and m["data"]["alpha"] == before["alpha"], m
        return errors, col

    with srv.client() as c:
        before = c.get("/api/sessions/default").json()
        errors, _col = run(go())
        time.sleep(0.1)  # a few stepping ticks
        after = c.get("/api/sessions/default").json()
    assert all(errors), errors
    assert any("alpha" in e for e in errors) and any("zzz" in e for e in errors)
    assert any("nested" in e for e in errors) and any("NaN" in e for e in errors)
    for k in ("alpha", "controller", "trajectory", "speed", "paused", "run", "controller_params", "mismatch"):
        assert after[k] == before[k]
    assert after["status"] == "running" and after["t"] > before["t"]


def test_oversized_message_closes_1009(srv: LiveServer) -> None:
    async def go() -> int | None:
        async with websockets.connect(srv.ws_url(), max_size=None) as ws:
            await next_of(ws, "state")
            await ws.send(json.dumps({"type": "patch", "data": {}, "token": "x" * (70 * 1024)}))
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await recv_json(ws)
            return ws.close_code

    assert run(go()) == 1009


def test_unknown_session_closes_4404(srv: LiveServer) -> None:
    async def go() -> tuple[int | None, str | None]:
        async with websockets.connect(srv.ws_url("no-such")) as ws:
            with pytest.raises(websockets.ConnectionClosed):
                await ws.recv()
            return ws.close_code, ws.close_reason

    code, reason = run(go())
    assert code == 4404 and reason and "no-such" in reason


def test_deleting_a_session_closes_its_streams(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.2}).json()["id"]

    async def go() -> int | None:
        async with websockets.connect(srv.ws_url(sid)) as ws:
            await next_of(ws, "samples")
            async with httpx.AsyncClient(base_url=srv.url) as h:
                assert (await h.delete(f"/api/sessions/{sid}")).status_code == 204
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await ws.recv()
            return ws.close_code

    assert run(go()) == 4404


def test_slow_reader_loses_nothing_and_does_not_hold_back_a_fast_one(srv: LiveServer) -> None:
    async def slow() -> Collector:
        col = Collector()
        async with websockets.connect(srv.ws_url(), close_timeout=0.5) as ws:
            await next_of(ws, "state")
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                m = await recv_json(ws)
                if m["type"] == "samples":
                    col.add(m)
                    await asyncio.sleep(0.3)  # far slower than the 40 batches a second
        return col

    async def both() -> tuple[Collector, Collector]:
        a, b = await asyncio.gather(slow(), collect(srv.ws_url(), 3.0))
        return a, b

    slow_col, fast_col = run(both())
    gaps = np.diff(fast_col.arrivals[5:])
    # Held back, the fast client would wait 0.3 s at every slow read; it keeps its ~25 ms rhythm.
    assert float(np.percentile(gaps, 95)) < 0.1 and float(np.max(gaps)) < 0.29, np.sort(gaps)[-5:]
    assert slow_col.k is not None and len(slow_col.sizes) >= 5


def test_client_beyond_the_buffer_is_disconnected_with_a_reason() -> None:
    """A client that stops reading: once the kernel buffers are full and its cursor has left
    the ring (1 s kept, at 10x speed) it is closed with a reason; another client goes on."""
    with live(backlog=1.0, send_timeout=120.0) as s, s.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.2,
                                            "speed": 10.0}).json()["id"]
        raw = socket.socket()
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        raw.connect(("127.0.0.1", s.port))
        raw.sendall((f"GET /ws/sessions/{sid} HTTP/1.1\r\nHost: 127.0.0.1:{s.port}\r\nUpgrade: websocket\r\n"
                     "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                     "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        hub = s.app.state.hub

        def stalled() -> bool:  # the raw client's cursor is behind what the ring still holds
            return any(cl.k < cl.buf.start for cl in list(hub.clients) if cl.sid == sid)

        try:
            async def watch() -> Collector:
                col = Collector()
                async with websockets.connect(s.ws_url(sid)) as ws:
                    deadline = time.monotonic() + 30
                    while not stalled():
                        assert time.monotonic() < deadline, "the silent client never fell behind"
                        m = await recv_json(ws)
                        if m["type"] == "samples":
                            col.add(m)
                    for _ in range(20):
                        m = await recv_json(ws)
                        if m["type"] == "samples":
                            col.add(m)
                return col

            col = run(watch())
            assert col.k is not None and col.k * T > 10  # the reading client kept going meanwhile
            raw.settimeout(10)
            tail = b""
            deadline = time.monotonic() + 30
            while b"fell behind" not in tail and time.monotonic() < deadline:
                chunk = raw.recv(1 << 20)
                if not chunk:
                    break
                tail = (tail + chunk)[-400:]
            assert b"fell behind" in tail
        finally:
            raw.close()
            c.delete(f"/api/sessions/{sid}")


def test_connections_per_address_are_bounded() -> None:
    with live(max_conn_per_ip=3) as s:
        async def go() -> tuple[int | None, str | None]:
            conns = [await websockets.connect(s.ws_url()) for _ in range(3)]
            try:
                for ws in conns:
                    await next_of(ws, "state")
                async with websockets.connect(s.ws_url()) as extra:
                    with pytest.raises(websockets.ConnectionClosed):
                        await extra.recv()
                    return extra.close_code, extra.close_reason
            finally:
                for ws in conns:
                    await ws.close()

        code, reason = run(go())
        assert code == 4429 and reason and "connections" in reason


def test_pause_and_single_step_over_the_websocket(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.2}).json()["id"]

    async def go() -> tuple[Collector, int]:
        col = Collector()
        async with websockets.connect(srv.ws_url(sid)) as ws:
            rd = Reader(ws)
            await asyncio.sleep(0.3)
            await ws.send(json.dumps({"type": "patch", "data": {"paused": True}}))
            await rd.wait_for(lambda m: m["type"] == "state" and m["data"]["paused"], 0)
            await asyncio.sleep(0.3)  # anything in flight has arrived
            n_before = len(rd.got)
            for _ in range(3):
                await ws.send(json.dumps({"type": "step"}))
            await asyncio.sleep(0.5)
            later = rd.got[n_before:]
            await ws.close()
            await rd.task
        for _, m in rd.got:
            if m["type"] == "samples":
                col.add(m)
            assert m["type"] != "error", m
        return col, sum(len(m["data"]["t"]) for _, m in later if m["type"] == "samples")

    col, stepped = run(go())
    with srv.client() as c:
        st = c.get(f"/api/sessions/{sid}").json()
        c.delete(f"/api/sessions/{sid}")
    assert stepped == 3  # exactly one sample per step, contiguous with what came before
    assert st["paused"] and st["status"] == "paused" and st["t"] == pytest.approx(col.k * T)
