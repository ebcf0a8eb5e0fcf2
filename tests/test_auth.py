"""Access: the control token (HTTP and websocket), the loopback rule of `serve`, websocket Origin."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import websockets

from _live_server import LiveServer, arun, live, next_of, recv_json
from exoassist.service.auth import bearer_token, is_loopback, origin_allowed, token_matches
from exoassist.service.config import ConfigError, ServiceConfig

TOKEN = "s3cret-token"
KEYS = ("controller", "trajectory", "omega", "alpha", "controller_params", "mismatch", "speed", "paused", "run")


@pytest.fixture(scope="module")
def srv() -> Iterator[LiveServer]:
    with live(token=TOKEN) as s:
        yield s


def settings(c: Any, sid: str = "default") -> dict[str, Any]:
    st = c.get(f"/api/sessions/{sid}").json()
    return {k: st[k] for k in KEYS}


CHANGES = [
    ("POST", "/api/sessions", {"controller": "none", "trajectory": "I", "alpha": 0.5}),
    ("PATCH", "/api/sessions/default", {"alpha": 0.9}),
    ("DELETE", "/api/sessions/default", None),
    ("POST", "/api/sessions/default/reset", None),
    ("POST", "/api/sessions/default/step", None),
]


@pytest.mark.parametrize("auth", [None, "Bearer wrong", "Bearer " + TOKEN + "x", "Basic " + TOKEN, "Bearer", TOKEN])
@pytest.mark.parametrize(("method", "path", "body"), CHANGES)
def test_changes_without_the_right_token_are_refused(srv: LiveServer, auth: str | None, method: str, path: str,
                                                     body: Any) -> None:
    with srv.client() as c:
        before = settings(c)
        n = len(c.get("/api/sessions").json())
        headers = {"authorization": auth} if auth else {}
        r = c.request(method, path, json=body, headers=headers)
        assert r.status_code == 401, r.text
        assert r.headers.get("www-authenticate") == "Bearer"
        assert "token" in r.json()["message"]
        assert settings(c) == before
        assert len(c.get("/api/sessions").json()) == n


def test_bad_body_without_token_is_401_not_422(srv: LiveServer) -> None:
    with srv.client() as c:
        r = c.patch("/api/sessions/default", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 401


def test_watching_needs_no_token(srv: LiveServer) -> None:
    with srv.client() as c:
        assert c.get("/api/sessions").status_code == 200
        assert c.get("/api/sessions/default").status_code == 200
        assert c.get("/api/sessions/default/export.csv").status_code == 200
        assert c.get("/api/health").status_code == 200

    async def go() -> dict[str, Any]:
        async with websockets.connect(srv.ws_url()) as ws:
            return await next_of(ws, "samples")

    assert arun(go())["type"] == "samples"


def test_the_right_token_changes(srv: LiveServer) -> None:
    h = {"authorization": f"Bearer {TOKEN}"}
    with srv.client() as c:
        r = c.post("/api/sessions", json={"controller": "none", "trajectory": "I", "alpha": 0.5}, headers=h)
        assert r.status_code == 201
        sid = r.json()["id"]
        assert c.patch(f"/api/sessions/{sid}", json={"alpha": 0.25}, headers=h).json()["alpha"] == 0.25
        assert c.post(f"/api/sessions/{sid}/reset", headers=h).status_code == 200
        assert c.patch(f"/api/sessions/{sid}", json={"paused": True}, headers=h).status_code == 200
        assert c.post(f"/api/sessions/{sid}/step", headers=h).status_code == 200
        assert c.delete(f"/api/sessions/{sid}", headers=h).status_code == 204


def test_websocket_changes_need_the_token(srv: LiveServer) -> None:
    async def go() -> tuple[list[str], float, float]:
        async with websockets.connect(srv.ws_url()) as ws:
            st = await next_of(ws, "state")
            alpha0 = st["data"]["alpha"]
            errors = []
            for token in (None, "wrong", TOKEN + " "):
                msg: dict[str, Any] = {"type": "patch", "data": {"alpha": 0.11}}
                if token is not None:
                    msg["token"] = token
                await ws.send(json.dumps(msg))
                errors.append((await next_of(ws, "error"))["message"])
            await ws.send(json.dumps({"type": "reset"}))
            errors.append((await next_of(ws, "error"))["message"])
            await ws.send(json.dumps({"type": "patch", "data": {"alpha": 0.12}, "token": TOKEN}))
            while True:
                m = await recv_json(ws)
                assert m["type"] != "error", m
                if m["type"] == "state" and m["data"]["alpha"] == 0.12:
                    break
            return errors, alpha0, m["data"]["alpha"]

    errors, alpha0, alpha1 = arun(go())
    assert all("401" in e for e in errors), errors
    assert alpha0 != 0.11 and alpha1 == 0.12
    with srv.client() as c:
        c.patch("/api/sessions/default", json={"alpha": alpha0}, headers={"authorization": f"Bearer {TOKEN}"})


def test_websocket_handshake_authorization_header_counts(srv: LiveServer) -> None:
    async def go() -> float:
        async with websockets.connect(srv.ws_url(), additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
            await next_of(ws, "state")
            await ws.send(json.dumps({"type": "patch", "data": {"alpha": 0.33}}))
            while True:
                m = await recv_json(ws)
                assert m["type"] != "error", m
                if m["type"] == "state" and m["data"]["alpha"] == 0.33:
                    return float(m["data"]["alpha"])

    assert arun(go()) == 0.33


def test_foreign_origin_refused_own_origin_accepted(srv: LiveServer) -> None:
    async def connect(origin: str) -> str:
        try:
            async with websockets.connect(srv.ws_url(), origin=origin) as ws:  # type: ignore[arg-type]
                return str((await recv_json(ws))["type"])
        except websockets.InvalidStatus as exc:
            return f"refused {exc.response.status_code}"

    assert arun(connect("http://evil.example")) == "refused 403"
    assert arun(connect(f"http://127.0.0.1:{srv.port + 1}")) == "refused 403"
    assert arun(connect("null")) == "refused 403"
    assert arun(connect(f"http://127.0.0.1:{srv.port}")) == "state"


def test_origin_rules() -> None:
    cfg = ServiceConfig(workers=0, allowed_origins=("http://localhost:5173",))
    assert origin_allowed(cfg, {"host": "lab:8000"})  # not a browser
    assert origin_allowed(cfg, {"host": "lab:8000", "origin": "http://lab:8000"})
    assert origin_allowed(cfg, {"host": "lab:8000", "origin": "http://localhost:5173"})
    assert not origin_allowed(cfg, {"host": "lab:8000", "origin": "http://lab:8001"})
    assert not origin_allowed(cfg, {"host": "lab:8000", "origin": "file://"})
    assert not origin_allowed(cfg, {"origin": "http://lab:8000"})


def test_token_helpers() -> None:
    assert token_matches(None, None) and token_matches(None, "x")
    assert token_matches("abc", "abc") and not token_matches("abc", "abd") and not token_matches("abc", None)
    assert not token_matches("abc", "ab") and not token_matches("abc", "\udcff")
    assert bearer_token("Bearer  t ") == "t" and bearer_token("bearer t") == "t"
    assert bearer_token("Basic t") is None and bearer_token("Bearer") is None and bearer_token(None) is None
    with pytest.raises(ConfigError, match="EXOASSIST_TOKEN"):
        ServiceConfig(token="", workers=0)
    with pytest.raises(ConfigError, match="EXOASSIST_TOKEN"):
        ServiceConfig(token="a\nb", workers=0)


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.2"])
def test_loopback_hosts(host: str) -> None:
    assert is_loopback(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.5", "example.org"])
def test_non_loopback_serve_without_token_refuses_to_start(host: str) -> None:
    assert not is_loopback(host)
    env = {k: v for k, v in os.environ.items() if k != "EXOASSIST_TOKEN"}
    exe = str(Path(sys.executable).with_name("exoassist"))
    proc = subprocess.run([exe, "serve", "--host", host, "--port", "1"],
                          env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--host {host}" in lines[0] and "EXOASSIST_TOKEN" in lines[0], proc.stderr


@pytest.mark.parametrize(("env", "args", "named"), [
    ({"EXOASSIST_MAX_SESSIONS": "0"}, [], "EXOASSIST_MAX_SESSIONS"),
    ({"EXOASSIST_IDLE_TIMEOUT": "soon"}, [], "EXOASSIST_IDLE_TIMEOUT"),
    ({"EXOASSIST_WORKERS": "999"}, [], "EXOASSIST_WORKERS"),
    ({}, ["--workers", "-1"], "--workers"),
    ({}, ["--port", "70000"], "--port"),
    ({}, ["--port", "8000", "--viser-port", "8000"], "--viser-port"),
])
def test_bad_serve_settings_refused_naming_them(env: dict[str, str], args: list[str], named: str) -> None:
    full = {k: v for k, v in os.environ.items() if k != "EXOASSIST_TOKEN"} | env
    proc = subprocess.run([str(Path(sys.executable).with_name("exoassist")), "serve", *args], env=full,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], proc.stderr
