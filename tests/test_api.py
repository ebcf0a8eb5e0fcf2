"""The HTTP API of the live service, against a real uvicorn server with real controllers.

Each refused request must name the field and leave the session exactly as it was.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from _live_server import LiveServer, arun, free_port, live
from exoassist.control import controller_names
from exoassist.model.params import DEFAULT_PARAMS_PATH, load_parameters
from exoassist.service.schema import WIRE_MODELS, wire_json_schema
from exoassist.sim.columns import COLUMNS

T = 0.005
SETTINGS = ("controller", "trajectory", "omega", "alpha", "controller_params", "mismatch", "speed", "paused", "run")


@pytest.fixture(scope="module")
def srv() -> Iterator[LiveServer]:
    with live() as s:
        yield s


def settings_of(state: dict[str, Any]) -> dict[str, Any]:
    return {k: state[k] for k in SETTINGS}


def make(client: Any, **body: Any) -> str:
    body = {"controller": "none", "trajectory": "I", "alpha": 0.5, **body}
    r = client.post("/api/sessions", json=body)
    assert r.status_code == 201, r.text
    sid: str = r.json()["id"]
    return sid


def test_health_docs_and_schema(srv: LiveServer) -> None:
    with srv.client() as c:
        assert c.get("/api/health").json() == {"status": "ok"}
        assert c.get("/docs").status_code == 200
        spec = c.get("/openapi.json").json()
        for path in ("/api/sessions", "/api/sessions/{sid}", "/api/sessions/{sid}/reset",
                     "/api/sessions/{sid}/step", "/api/sessions/{sid}/export.csv", "/api/runs"):
            assert path in spec["paths"], path
        assert c.get("/").status_code == 200
        served = c.get("/api/schema").json()
    schema = wire_json_schema()
    assert served == json.loads(json.dumps(schema))
    for m in WIRE_MODELS:
        assert m.__name__ in schema["$defs"]
    for name in ("ClientMessage", "ServerMessage", "SessionState", "SamplesMessage", "RunSummary", "RunDetail",
                 "SettingsChange"):
        assert name in schema["$defs"]
    assert schema["$defs"]["SessionPatch"]["additionalProperties"] is False
    assert set(schema["$defs"]["SampleColumns"]["required"]) == set(COLUMNS)


def test_default_session_runs_in_real_time(srv: LiveServer) -> None:
    with srv.client() as c:
        ids = [s["id"] for s in c.get("/api/sessions").json()]
        assert "default" in ids
        a = c.get("/api/sessions/default").json()
        t0 = time.monotonic()
        time.sleep(1.0)
        b = c.get("/api/sessions/default").json()
        wall = time.monotonic() - t0
    assert a["status"] == "running" and b["run"] == a["run"]
    assert 0.8 * wall < b["t"] - a["t"] < 1.2 * wall + 0.1
    expected = {"id", "controller", "trajectory", "omega", "alpha", "controller_params", "mismatch", "speed",
                "paused", "t", "run", "status", "error", "events", "F_m_min", "F_m_max"}
    assert set(a) == expected
    # The force limits are the plant's, from the parameter file (the paper's +-1500 N).
    params = load_parameters(DEFAULT_PARAMS_PATH)
    assert (a["F_m_min"], a["F_m_max"]) == (params.F_m_min, params.F_m_max) == (-1500.0, 1500.0)
    assert a["controller"] == ("nmpc" if "nmpc" in controller_names() else "none")


def test_controllers_listed_with_their_fields(srv: LiveServer) -> None:
    with srv.client() as c:
        info = {x["name"]: x for x in c.get("/api/controllers").json()}
    assert set(info) == set(controller_names())
    if "pid" in info:
        kp = next(f for f in info["pid"]["fields"] if f["name"] == "kp")
        assert kp["kind"] == "number" and kp["lo"] <= kp["default"] <= kp["hi"]


def test_create_get_patch_delete(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = make(c, trajectory="II", alpha=0.3, speed=2.0)
        st = c.get(f"/api/sessions/{sid}").json()
        assert (st["id"], st["trajectory"], st["alpha"], st["speed"], st["paused"]) == (sid, "II", 0.3, 2.0, False)
        assert sid in [s["id"] for s in c.get("/api/sessions").json()]
        r = c.patch(f"/api/sessions/{sid}", json={"alpha": 0.8})
        assert r.status_code == 200 and r.json()["alpha"] == 0.8 and r.json()["run"] == st["run"]
        assert c.get(f"/api/sessions/{sid}").json()["alpha"] == 0.8
        assert c.delete(f"/api/sessions/{sid}").status_code == 204
        assert c.get(f"/api/sessions/{sid}").status_code == 404
        assert c.delete(f"/api/sessions/{sid}").status_code == 404
        assert c.delete("/api/sessions/default").status_code == 409


def test_speed_scales_simulation_time(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = make(c, speed=3.0)
        time.sleep(0.3)
        a = c.get(f"/api/sessions/{sid}").json()["t"]
        t0 = time.monotonic()
        time.sleep(1.0)
        b = c.get(f"/api/sessions/{sid}").json()["t"]
        wall = time.monotonic() - t0
        c.delete(f"/api/sessions/{sid}")
    assert 2.5 * wall < b - a < 3.5 * wall + 0.1


def test_pause_step_resume_reset(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = make(c)
        assert c.post(f"/api/sessions/{sid}/step").status_code == 409  # running
        st = c.patch(f"/api/sessions/{sid}", json={"paused": True}).json()
        assert st["paused"] and st["status"] == "paused"
        time.sleep(0.2)
        t_paused = c.get(f"/api/sessions/{sid}").json()["t"]
        time.sleep(0.3)
        assert c.get(f"/api/sessions/{sid}").json()["t"] == t_paused
        for i in range(1, 4):
            r = c.post(f"/api/sessions/{sid}/step")
            assert r.status_code == 200
            assert r.json()["t"] == pytest.approx(t_paused + i * T)
        run = r.json()["run"]
        r = c.post(f"/api/sessions/{sid}/reset")
        assert r.status_code == 200 and r.json()["run"] == run + 1 and r.json()["t"] == 0.0
        st = c.patch(f"/api/sessions/{sid}", json={"paused": False}).json()
        assert st["status"] == "running"
        time.sleep(0.3)
        assert c.get(f"/api/sessions/{sid}").json()["t"] > 0.1
        c.delete(f"/api/sessions/{sid}")


def test_controller_swap_keeps_run_trajectory_change_starts_one(srv: LiveServer) -> None:
    others = [n for n in controller_names() if n != "none"]
    if not others:
        pytest.skip("only the passive controller is registered")
    with srv.client() as c:
        sid = make(c)
        time.sleep(0.3)
        before = c.get(f"/api/sessions/{sid}").json()
        r = c.patch(f"/api/sessions/{sid}", json={"controller": others[0]})
        assert r.status_code == 200, r.text
        after = r.json()
        assert after["controller"] == others[0] and after["run"] == before["run"] and after["t"] >= before["t"]
        assert after["controller_params"]  # the new controller's full Config
        r = c.patch(f"/api/sessions/{sid}", json={"trajectory": "III"})
        assert r.json()["run"] == before["run"] + 1 and r.json()["t"] == 0.0
        r = c.patch(f"/api/sessions/{sid}", json={"mismatch": {"m_p": 0.2}})
        assert r.json()["mismatch"] == {"m_p": 0.2} and r.json()["run"] == before["run"] + 2
        r = c.patch(f"/api/sessions/{sid}", json={"mismatch": {"m_p": 0.0}})
        assert r.json()["mismatch"] == {}
        c.delete(f"/api/sessions/{sid}")


BAD_CHANGES: list[tuple[dict[str, Any], str]] = [
    ({"alpha": 1.5}, "alpha"),
    ({"alpha": -0.1}, "alpha"),
    ({"alpha": "0.5"}, "alpha"),
    ({"alpha": True}, "alpha"),
    ({"alpha": None, "bogus": 1}, "bogus"),
    ({"trajectory": "IV"}, "trajectory"),
    ({"controller": "nope"}, "controller"),
    ({"speed": 0.05}, "speed"),
    ({"speed": 11}, "speed"),
    ({"omega": 0}, "omega"),
    ({"omega": 1e300}, "omega"),
    ({"paused": "yes"}, "paused"),
    ({"mismatch": {"nope": 0.1}}, "mismatch"),
    ({"mismatch": {"m_p": 0.95}}, "mismatch"),
    ({"mismatch": {"F_m_max": 0.1}}, "mismatch"),
    ({"F_m_max": 2000.0}, "F_m_max"),  # the limits are read-only: not a setting
    ({"controller_params": {"no_such_field": 1.0}}, "controller_params"),
    ({"controller_params": [1, 2]}, "controller_params"),
]


@pytest.mark.parametrize(("body", "field"), BAD_CHANGES)
def test_bad_patch_refused_naming_the_field_nothing_changed(srv: LiveServer, body: dict[str, Any], field: str) -> None:
    with srv.client() as c:
        before = c.get("/api/sessions/default").json()
        r = c.patch("/api/sessions/default", json=body)
        after = c.get("/api/sessions/default").json()
    assert r.status_code == 422, r.text
    assert field in r.json()["message"], r.json()
    assert settings_of(after) == settings_of(before)
    assert after["status"] == "running" and after["t"] >= before["t"]


def test_bad_numbers_in_raw_json_refused(srv: LiveServer) -> None:
    with srv.client() as c:
        before = c.get("/api/sessions/default").json()
        for text in ('{"alpha": NaN}', '{"alpha": Infinity}', '{"alpha": -Infinity}', '{"alpha": 1e400}',
                     '{"speed": 1' + "0" * 400 + "}"):
            r = c.patch("/api/sessions/default", content=text, headers={"content-type": "application/json"})
            assert r.status_code == 422, (text, r.text)
            assert "alpha" in r.json()["message"] or "speed" in r.json()["message"]
        assert settings_of(c.get("/api/sessions/default").json()) == settings_of(before)


def test_controller_param_range_checked_by_its_config(srv: LiveServer) -> None:
    if "pid" not in controller_names():
        pytest.skip("pid not registered")
    with srv.client() as c:
        sid = make(c, controller="pid")
        before = c.get(f"/api/sessions/{sid}").json()
        r = c.patch(f"/api/sessions/{sid}", json={"controller_params": {"kp": -1.0}})
        assert r.status_code == 422 and "controller_params.kp" in r.json()["message"], r.text
        r = c.patch(f"/api/sessions/{sid}", json={"controller_params": {"kp": "high"}})
        assert r.status_code == 422 and "kp" in r.json()["message"], r.text
        assert settings_of(c.get(f"/api/sessions/{sid}").json()) == settings_of(before)
        r = c.patch(f"/api/sessions/{sid}", json={"controller_params": {"kp": 5.0}})
        assert r.status_code == 200 and r.json()["controller_params"]["kp"] == 5.0
        assert r.json()["controller_params"]["ki"] == before["controller_params"]["ki"]  # merged
        c.delete(f"/api/sessions/{sid}")


def test_bad_create_refused(srv: LiveServer) -> None:
    with srv.client() as c:
        n = len(c.get("/api/sessions").json())
        for body, field in [({"trajectory": "I", "alpha": 0.5}, "controller"),
                            ({"controller": "none", "alpha": 0.5}, "trajectory"),
                            ({"controller": "none", "trajectory": "I"}, "alpha"),
                            ({"controller": "none", "trajectory": "I", "alpha": 2}, "alpha"),
                            ({"controller": "none", "trajectory": "I", "alpha": 0.5, "x": 1}, "x")]:
            r = c.post("/api/sessions", json=body)
            assert r.status_code == 422 and field in r.json()["message"], r.text
        assert len(c.get("/api/sessions").json()) == n


def test_unknown_session_404(srv: LiveServer) -> None:
    with srv.client() as c:
        for method, path in [("GET", ""), ("PATCH", ""), ("DELETE", ""), ("POST", "/reset"), ("POST", "/step"),
                             ("GET", "/export.csv")]:
            r = c.request(method, f"/api/sessions/nope{path}", json={} if method == "PATCH" else None)
            assert r.status_code == 404, (method, path, r.text)
            assert "nope" in r.json()["message"]


def test_session_limit(srv: LiveServer) -> None:
    with srv.client() as c:
        made = []
        while True:
            r = c.post("/api/sessions", json={"controller": "none", "trajectory": "III", "alpha": 0.1})
            if r.status_code != 201:
                break
            made.append(r.json()["id"])
            assert len(made) <= srv.config.max_sessions
        assert r.status_code == 429 and "at most" in r.json()["message"]
        assert len(c.get("/api/sessions").json()) == srv.config.max_sessions
        for sid in made:
            assert c.delete(f"/api/sessions/{sid}").status_code == 204


def test_export_csv_has_simulate_columns_and_contiguous_rows(srv: LiveServer) -> None:
    with srv.client() as c:
        sid = make(c, trajectory="III")
        time.sleep(0.6)
        r = c.get(f"/api/sessions/{sid}/export.csv")
        c.delete(f"/api/sessions/{sid}")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert tuple(rows[0]) == COLUMNS
    data = np.array(rows[1:], dtype=float)
    assert data.shape[0] >= 80 and data.shape[1] == len(COLUMNS)
    assert np.all(np.isfinite(data))
    np.testing.assert_allclose(data[:, 0], np.arange(data.shape[0]) * T, atol=1e-9)
    np.testing.assert_allclose(data[:, COLUMNS.index("error")],
                               data[:, COLUMNS.index("F_sr")] - data[:, COLUMNS.index("F_s")], atol=1e-6)


def test_export_reads_the_recorded_run(tmp_path: Path) -> None:
    """With recording on, export.csv is the whole current run from the store."""
    with live(record=True, data_dir=tmp_path, backlog=1.0) as s, s.client() as c:
        sid = make(c, trajectory="III", speed=4.0)
        time.sleep(1.0)  # 4 s of simulation > the 1 s kept in memory
        r = c.get(f"/api/sessions/{sid}/export.csv")
        runs = c.get("/api/runs").json()
    data = np.loadtxt(io.StringIO(r.text), delimiter=",", skiprows=1)
    assert data.shape[0] > 1.0 / T * 1.5  # more than the memory backlog
    np.testing.assert_allclose(data[:, 0], np.arange(data.shape[0]) * T, atol=1e-9)
    assert any(run["session"] == sid for run in runs)


def test_sigterm_shuts_down_cleanly_and_flushes_runs(tmp_path: Path) -> None:
    port = free_port()
    env = {**os.environ, "EXOASSIST_DATA": str(tmp_path), "EXOASSIST_WORKERS": "1"}
    env.pop("EXOASSIST_TOKEN", None)
    proc = subprocess.Popen([sys.executable, "-m", "exoassist.cli.main", "serve", "--port", str(port), "--no-viser",
                             "--log-level", "warning"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        import httpx

        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.1)
        time.sleep(1.0)
        t_live = httpx.get(f"http://127.0.0.1:{port}/api/sessions/default").json()["t"]
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = proc.stderr.read().decode() if proc.stderr else ""
    assert rc == 0, err
    assert "Traceback" not in err, err
    from exoassist.service.store import RunStore

    store = RunStore(tmp_path, readonly=True)
    runs = store.list_runs()
    assert [r["session"] for r in runs] == ["default"]
    assert runs[0]["status"] == "stopped"
    assert runs[0]["n_samples"] * T >= t_live  # everything up to the shutdown was flushed
    samples = store.samples(runs[0]["id"])
    np.testing.assert_allclose(samples[:, 0], np.arange(samples.shape[0]) * T, atol=1e-9)
    assert math.isfinite(float(samples[-1, 0]))


def test_idle_sessions_are_reaped_never_default_nor_watched() -> None:
    import asyncio

    import websockets

    with live(idle_timeout=1.0) as s, s.client() as c:
        idle = make(c)
        watched = make(c)

        async def watch() -> None:
            async with websockets.connect(s.ws_url(watched)) as ws:
                end = time.monotonic() + 3.5
                while time.monotonic() < end:
                    await asyncio.wait_for(ws.recv(), 5)

        arun(watch())
        ids = {x["id"] for x in c.get("/api/sessions").json()}
        assert idle not in ids and watched in ids and "default" in ids
        assert c.get(f"/api/sessions/{idle}").status_code == 404


def test_a_dead_worker_fails_its_sessions_and_reset_recovers() -> None:
    with live(workers=1) as s, s.client() as c:
        sid = make(c)
        pid = s.app.state.manager.worker_pids()[0]
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while c.get(f"/api/sessions/{sid}").json()["status"] != "error":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        st = c.get(f"/api/sessions/{sid}").json()
        assert "worker process" in st["error"]
        assert c.get("/api/sessions/default").json()["status"] == "error"
        deadline = time.monotonic() + 30
        while True:  # the worker is restarted; a reset rebuilds the simulation there
            r = c.post(f"/api/sessions/{sid}/reset")
            if r.status_code == 200:
                break
            assert r.status_code == 409 and time.monotonic() < deadline, r.text
            time.sleep(0.2)
        assert r.json()["status"] == "running" and s.app.state.manager.worker_pids()[0] != pid
        time.sleep(0.3)
        assert c.get(f"/api/sessions/{sid}").json()["t"] > 0.1


def test_in_flight_requests_per_address_are_bounded() -> None:
    import socket

    with live(max_conn_per_ip=2) as s, s.client() as c:
        held = []
        for _ in range(2):  # two requests that never finish sending their body
            sock = socket.create_connection(("127.0.0.1", s.port))
            sock.sendall(b"PATCH /api/sessions/default HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                         b"Content-Length: 20\r\n\r\n{")
            held.append(sock)
        time.sleep(0.3)
        r = c.get("/api/sessions/default")
        assert r.status_code == 429 and "at once" in r.json()["message"]
        for sock in held:
            sock.close()
        time.sleep(0.3)
        assert c.get("/api/sessions/default").status_code == 200


def test_a_second_server_on_the_same_data_directory_refuses_to_start(tmp_path: Path) -> None:
    from exoassist.service.store import RunStore

    with RunStore(tmp_path):  # holds the recording lock, as a running server does
        env = {**os.environ, "EXOASSIST_DATA": str(tmp_path)}
        env.pop("EXOASSIST_TOKEN", None)
        proc = subprocess.run([str(Path(sys.executable).with_name("exoassist")), "serve", "--port", str(free_port()),
                               "--no-viser"], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("exoassist serve: error: EXOASSIST_DATA: cannot record")
