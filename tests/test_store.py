"""The run store (service/store.py) and its HTTP API (service/runs_api.py) on a real SQLite file."""

from __future__ import annotations

import csv
import io
import math
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exoassist.control.base import make_controller
from exoassist.model.params import default_parameters
from exoassist.model.trajectory import builtin_trajectory
from exoassist.service import runs_api
from exoassist.service.store import (
    DB_FILENAME,
    MAX_CHUNK_ROWS,
    RunStore,
    StoreError,
    UnknownRunError,
    compute_metrics,
    default_db_path,
)
from exoassist.sim import metrics as sim_metrics
from exoassist.sim.columns import COLUMNS, INDEX
from exoassist.sim.simulation import Simulation, SimulationConfig

T = 0.005
NCOL = len(COLUMNS)


def rows(k0: int, n: int, rng: np.random.Generator | None = None, scale: float = 100.0) -> np.ndarray:
    """n rows with t = (k0 + i) T and random other columns."""
    rng = rng or np.random.default_rng(k0)
    a = rng.standard_normal((n, NCOL)) * scale
    a[:, 0] = (k0 + np.arange(n)) * T
    return a


@pytest.fixture
def store(tmp_path: Path):
    s = RunStore(tmp_path, flush_interval=0.05)
    yield s
    s.close()


# ---------------------------------------------------------------- paths and opening

def test_default_path_from_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EXOASSIST_DATA", str(tmp_path / "d"))
    assert default_db_path() == tmp_path / "d" / DB_FILENAME
    assert default_db_path(tmp_path / "x.sqlite3") == tmp_path / "x.sqlite3"
    monkeypatch.delenv("EXOASSIST_DATA")
    assert default_db_path() == Path("data") / DB_FILENAME


def test_wal_mode_and_schema_version(store: RunStore) -> None:
    store.start_run("s", {})
    store.flush()
    conn = sqlite3.connect(store.path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    conn.close()


def test_second_writer_refused(store: RunStore) -> None:
    with pytest.raises(StoreError, match="another exoassist process"):
        RunStore(store.path.parent)


def test_newer_schema_and_foreign_database_refused(tmp_path: Path) -> None:
    s = RunStore(tmp_path / "a")
    s.close()
    conn = sqlite3.connect(s.path)
    conn.execute("PRAGMA user_version=99")
    conn.close()
    with pytest.raises(StoreError, match="schema version 99"):
        RunStore(tmp_path / "a")
    other = tmp_path / "b" / DB_FILENAME
    other.parent.mkdir()
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE x (y)")
    conn.close()
    with pytest.raises(StoreError, match="not an exoassist run store"):
        RunStore(tmp_path / "b")
    garbage = tmp_path / "c" / DB_FILENAME
    garbage.parent.mkdir()
    garbage.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="not a usable run database"):
        RunStore(tmp_path / "c")


def test_bad_options_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="flush_interval"):
        RunStore(tmp_path, flush_interval=5.0)
    with pytest.raises(ValueError, match="flush_interval"):
        RunStore(tmp_path, flush_interval=math.nan)
    with pytest.raises(ValueError, match="synchronous"):
        RunStore(tmp_path, synchronous="OFF")  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="no run database"):
        RunStore(tmp_path / "nothing", readonly=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(StoreError, match="cannot create the run directory"):
        RunStore(tmp_path / "file" / "sub")


# ---------------------------------------------------------------- round trip

def test_samples_round_trip_exactly_across_chunks(store: RunStore) -> None:
    rng = np.random.default_rng(7)
    data = rows(0, 2 * MAX_CHUNK_ROWS + 123, rng)
    data[5, 1:] = [-0.0, 5e-324, 1e308, -1e-308, math.pi, 1 / 3, 0.1, 2.0**-1074, -2.5e300, 7, 8, 9]
    r = store.start_run("s", {"controller": "none"})
    store.append(r, data[:10])
    store.append(r, data[10])  # a single row
    store.append(r, data[11:])  # more than two chunks in one commit
    store.flush()
    back = store.samples(r)
    assert back.shape == data.shape
    assert np.array_equal(back, data)
    assert np.array_equal(np.signbit(back), np.signbit(data))  # -0.0 kept
    run = store.get_run(r)
    assert run["n_samples"] == data.shape[0]
    # squares of 1e308 overflow: such a metric is left out, never stored as inf (nor wedging the writer)
    assert "rms_error" in run["metrics"] or "ise" not in run["metrics"]
    assert all(math.isfinite(v) for v in run["metrics"].values())


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sizes=st.lists(st.integers(1, 400), min_size=1, max_size=8),
       seed=st.integers(0, 2**32 - 1), waits=st.lists(st.booleans(), min_size=8, max_size=8))
def test_any_batching_gives_the_same_samples_and_metrics(tmp_path_factory: pytest.TempPathFactory,
                                                         sizes: list[int], seed: int, waits: list[bool]) -> None:
    data = rows(0, sum(sizes), np.random.default_rng(seed))
    with RunStore(tmp_path_factory.mktemp("h"), flush_interval=0.01) as s:
        r = s.start_run("s", {}, control_period=T, F_m_limits=(-50.0, 50.0))
        k = 0
        for n, w in zip(sizes, waits, strict=False):
            s.append(r, data[k:k + n])
            k += n
            if w:
                time.sleep(0.015)  # let some commits happen in between
        s.flush()
        assert np.array_equal(s.samples(r), data)
        got = s.get_run(r)["metrics"]
    want = compute_metrics(data, T, (-50.0, 50.0))
    assert got.keys() == want.keys()
    for key, v in want.items():
        assert got[key] == pytest.approx(v, rel=1e-12, abs=1e-12), key


def test_csv_header_and_values(store: RunStore) -> None:
    data = rows(0, 3000)
    r = store.start_run("s", {})
    for k0, k1 in ((0, 1001), (1001, 1500), (1500, 3000)):  # three chunks
        store.append(r, data[k0:k1])
        store.flush()
    text = "".join(store.iter_csv(r, rows_per_piece=500))
    lines = text.splitlines()
    assert lines[0] == ",".join(COLUMNS) == "t,phi,dphi,ddphi,y_m,dy_m,F_m,F_s,F_sr,error,tau_req,tau_e,tau_h"
    parsed = np.array([[float(x) for x in rec] for rec in csv.reader(io.StringIO("\n".join(lines[1:])))])
    assert np.array_equal(parsed, data)  # shortest round-trip repr: exact
    for stride in (2, 7, 1000, 5000):
        lines = "".join(store.iter_csv(r, rows_per_piece=100, stride=stride)).splitlines()
        assert np.array_equal(np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]]), data[::stride])
    with pytest.raises(ValueError, match="stride"):
        store.iter_csv(r, stride=0)
    empty = store.start_run("s", {})
    assert "".join(store.iter_csv(empty)) == ",".join(COLUMNS) + "\n"


def test_unknown_run(store: RunStore) -> None:
    for call in (store.get_run, store.samples, store.iter_csv, store.settings_history):
        with pytest.raises(UnknownRunError):
            call(12345)
        with pytest.raises(UnknownRunError):
            call(-1)
        with pytest.raises(UnknownRunError):
            call(2**70)


# ---------------------------------------------------------------- settings and metrics

def test_settings_history_in_order(store: RunStore) -> None:
    r = store.start_run("lab", {"controller": "nmpc", "alpha": 0.5, "omega": 1.0})
    store.record_settings(r, 1.25, {"alpha": 0.3})
    store.record_settings(r, 2.5, {"controller": "pid", "kp": 1.5})
    store.record_settings(r, 2.5, {"speed": 2.0})
    run = store.get_run(r)
    assert run["settings"] == {"controller": "nmpc", "alpha": 0.5, "omega": 1.0}
    assert run["session"] == "lab"
    assert run["settings_history"] == [
        {"t": 1.25, "settings": {"alpha": 0.3}},
        {"t": 2.5, "settings": {"controller": "pid", "kp": 1.5}},
        {"t": 2.5, "settings": {"speed": 2.0}},
    ]
    assert store.settings_history(r) == run["settings_history"]


def test_metrics_hand_worked(store: RunStore) -> None:
    # 10 rows, error = 2 N, F_m = -3 N, tau_h = 1 N m, tau_req = 4 N m, T = 5 ms
    a = np.zeros((10, NCOL))
    a[:, 0] = np.arange(10) * T
    a[:, INDEX["error"]] = 2.0
    a[:, INDEX["F_m"]] = -3.0
    a[3, INDEX["F_m"]] = 1500.0  # at the limit
    a[:, INDEX["tau_h"]] = 1.0
    a[:, INDEX["tau_req"]] = 4.0
    r = store.start_run("s", {"control_period": T}, F_m_limits=(-1500.0, 1500.0))
    store.append(r, a[:4])
    store.append(r, a[4:])
    m = store.get_run(r)["metrics"]
    assert m["n_samples"] == 10
    assert m["t_end"] == pytest.approx(0.045)
    assert m["rms_error"] == pytest.approx(2.0)
    assert m["ise"] == pytest.approx(4.0 * 10 * T)  # sum e^2 T = 0.2 N^2 s
    assert m["max_abs_F_m"] == 1500.0
    assert m["saturated_fraction"] == pytest.approx(0.1)
    assert m["rms_tau_h"] == pytest.approx(1.0)
    assert m["effort_saved"] == pytest.approx(0.75)
    store.finish(r, {"solver_fallbacks": 3, "rms_error": 99.0})
    m2 = store.get_run(r)["metrics"]
    assert m2["solver_fallbacks"] == 3 and isinstance(m2["solver_fallbacks"], int)
    assert m2["rms_error"] == pytest.approx(2.0)  # computed from the samples, not taken from the caller


def test_metrics_match_sim_metrics_on_a_real_run(store: RunStore) -> None:
    params = default_parameters()
    sim = Simulation(SimulationConfig(params, builtin_trajectory("III"), alpha=0.5, control_period=T),
                     make_controller("none"))
    data = sim.run(2.0)
    r = store.start_run("real", {"controller": "none", "trajectory": "III"}, control_period=T,
                        F_m_limits=(params.F_m_min, params.F_m_max))
    for i in range(0, data.shape[0], 7):
        store.append(r, data[i:i + 7])
    store.finish(r)
    got = store.get_run(r)
    assert got["status"] == "finished" and got["ended_at"] is not None
    want = sim_metrics.compute_metrics(data, T, params.F_m_min, params.F_m_max)
    for key in ("ise", "rms_error", "max_abs_error", "max_abs_F_m", "saturated_fraction", "rms_tau_h", "rms_F_m"):
        assert got["metrics"][key] == pytest.approx(getattr(want, key), rel=1e-12), key
    assert want.ise > 0


# ---------------------------------------------------------------- refusals (nothing stored)

@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("col", [0, INDEX["F_s"], NCOL - 1])
def test_non_finite_rows_refused(store: RunStore, bad: float, col: int) -> None:
    r = store.start_run("s", {})
    store.append(r, rows(0, 5))
    b = rows(5, 5)
    b[2, col] = bad
    with pytest.raises(ValueError, match=f"row 2 has {COLUMNS[col]} = "):
        store.append(r, b)
    store.append(r, rows(5, 5))  # the run carries on after the refused batch
    store.flush()
    s = store.samples(r)
    assert s.shape == (10, NCOL) and np.isfinite(s).all()


def test_bad_appends_refused(store: RunStore) -> None:
    r = store.start_run("s", {})
    store.append(r, rows(0, 5))
    with pytest.raises(ValueError, match="shape"):
        store.append(r, np.zeros((3, 12)))
    with pytest.raises(ValueError):
        store.append(r, [["a"] * NCOL])
    with pytest.raises(ValueError, match="increase strictly"):
        store.append(r, rows(4, 3))  # overlaps the stored t = 0.02
    back = rows(5, 3)
    back[1, 0] = back[0, 0]
    with pytest.raises(ValueError, match="increase strictly"):
        store.append(r, back)
    with pytest.raises(ValueError, match="not open"):
        store.append(999, rows(0, 1))
    store.finish(r)
    with pytest.raises(ValueError, match="not open"):
        store.append(r, rows(5, 1))
    with pytest.raises(ValueError, match="not open"):
        store.finish(r)
    assert store.get_run(r)["n_samples"] == 5


def test_bad_settings_and_metrics_refused(store: RunStore) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        store.start_run("s", {"alpha": math.nan})
    with pytest.raises(ValueError, match="not JSON-serializable"):
        store.start_run("s", {"x": object()})
    with pytest.raises(ValueError, match="session id"):
        store.start_run("", {})
    with pytest.raises(ValueError, match="session id"):
        store.start_run("x" * 1000, {})
    with pytest.raises(ValueError, match="JSON object"):
        store.start_run("s", [1, 2])  # type: ignore[arg-type]
    r = store.start_run("s", {})
    with pytest.raises(ValueError, match="finite"):
        store.record_settings(r, math.inf, {"alpha": 0.1})
    with pytest.raises(ValueError, match="non-finite"):
        store.record_settings(r, 1.0, {"alpha": math.inf})
    with pytest.raises(ValueError, match="finite"):
        store.finish(r, {"ise": math.nan})
    with pytest.raises(ValueError, match="number"):
        store.finish(r, {"ise": "low"})
    assert store.is_open(r)
    assert store.settings_history(r) == []
    assert [x["id"] for x in store.list_runs()] == [r]


def test_closed_and_readonly_refuse_writes(tmp_path: Path) -> None:
    s = RunStore(tmp_path)
    r = s.start_run("s", {})
    s.append(r, rows(0, 3))
    s.close()
    s.close()  # idempotent
    with pytest.raises(StoreError, match="closed"):
        s.append(r, rows(3, 1))
    with pytest.raises(StoreError, match="closed"):
        s.start_run("s", {})
    ro = RunStore(tmp_path, readonly=True)
    assert ro.samples(r).shape == (3, NCOL)
    with pytest.raises(StoreError, match="read-only"):
        ro.start_run("s", {})


# ---------------------------------------------------------------- restart, concurrency, failures

def test_restart_keeps_runs_and_continues_ids(tmp_path: Path) -> None:
    s = RunStore(tmp_path)
    a = s.start_run("a", {"alpha": 0.1})
    s.append(a, rows(0, 100))
    s.finish(a)
    b = s.start_run("b", {"alpha": 0.2})
    s.append(b, rows(0, 50))
    s.close()  # b was still open: a clean shutdown ends it as "stopped"
    s2 = RunStore(tmp_path)
    runs = {x["id"]: x for x in s2.list_runs()}
    assert runs[a]["status"] == "finished" and runs[a]["n_samples"] == 100
    assert runs[b]["status"] == "stopped" and runs[b]["ended_at"] is not None and runs[b]["n_samples"] == 50
    c = s2.start_run("a", {})
    assert c > b
    assert [x["id"] for x in s2.list_runs(session="a")] == [c, a]  # newest first
    assert [x["id"] for x in s2.list_runs(limit=1)] == [c]
    assert [x["id"] for x in s2.list_runs(limit=1, offset=1)] == [b]
    assert np.array_equal(s2.samples(a), rows(0, 100))
    s2.close()


def test_reads_concurrent_with_writes(tmp_path: Path) -> None:
    s = RunStore(tmp_path, flush_interval=0.02)
    r = s.start_run("s", {})
    total = 60 * 40
    done = threading.Event()
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            for k in range(0, total, 40):
                s.append(r, rows(k, 40))
                time.sleep(0.002)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
        finally:
            done.set()

    threading.Thread(target=writer).start()
    seen = []
    while not done.is_set() or len(seen) < 3:
        got = s.samples(r)
        n = got.shape[0]
        seen.append(n)
        # every read is a contiguous prefix of what was written
        assert np.array_equal(got[:, 0], np.arange(n) * T)
        listed = s.list_runs()[0]
        assert listed["n_samples"] >= n
        if done.is_set():
            break
    s.flush()
    assert not errors
    assert seen == sorted(seen) and seen[-1] <= total
    assert s.samples(r).shape[0] == total and len(set(seen)) > 2  # reads really overlapped the writes
    s.close()


def test_commit_failure_keeps_the_data_and_retries(store: RunStore) -> None:
    real = store._conn
    fails = {"n": 2}

    class Flaky:
        def __getattr__(self, name: str) -> Any:
            return getattr(real, name)

        def execute(self, sql: str, *args: Any) -> Any:
            if sql.startswith("INSERT INTO chunks") and fails["n"] > 0:
                fails["n"] -= 1
                raise sqlite3.OperationalError("disk I/O error (injected)")
            return real.execute(sql, *args)  # type: ignore[union-attr]

    r = store.start_run("s", {}, control_period=T)
    store.flush()
    store._conn = Flaky()  # type: ignore[assignment]
    store.append(r, rows(0, 100))
    with pytest.raises(StoreError, match="injected"):
        store.flush()  # first failure reported to the waiter
    assert store.stats()["last_error"] is not None
    store.append(r, rows(100, 100))
    deadline = time.monotonic() + 5
    while store.stats()["last_error"] is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    store.flush()
    store._conn = real
    assert np.array_equal(store.samples(r), np.concatenate([rows(0, 100), rows(100, 100)]))
    m = store.get_run(r)["metrics"]
    assert m["n_samples"] == 200  # nothing counted twice by the retries
    assert m["rms_error"] == pytest.approx(compute_metrics(store.samples(r))["rms_error"])


def test_failing_disk_bounds_the_backlog(tmp_path: Path) -> None:
    store = RunStore(tmp_path, flush_interval=0.02, max_backlog_rows=250)
    real = store._conn
    broken = {"on": True}

    class Broken:
        def __getattr__(self, name: str) -> Any:
            return getattr(real, name)

        def execute(self, sql: str, *args: Any) -> Any:
            if broken["on"] and sql.startswith("INSERT INTO chunks"):
                raise sqlite3.OperationalError("database or disk is full (injected)")
            return real.execute(sql, *args)  # type: ignore[union-attr]

    a = store.start_run("a", {})
    store.flush()
    store._conn = Broken()  # type: ignore[assignment]
    for k in range(0, 400, 50):
        store.append(a, rows(k, 50))  # never raises: the simulation must carry on
    assert store.stats()["dropped_rows"] == 150
    store.append(a, rows(400, 10))  # a truncated run stays truncated (no gap in its record)
    broken["on"] = False
    store._conn = real
    store.finish(a)
    store.flush()  # the backlog drains once the disk works again
    b = store.start_run("b", {})  # the next run records normally
    store.append(b, rows(0, 20))
    store.flush()
    assert np.array_equal(store.samples(a), np.concatenate([rows(k, 50) for k in range(0, 250, 50)]))
    assert store.get_run(a)["metrics"]["dropped_rows"] == 160
    assert store.samples(b).shape == (20, NCOL)
    store.close()


def test_many_sessions_sustained(tmp_path: Path) -> None:
    """Throughput sanity (the numbers are in benchmarks/bench_store.py): 40 runs x 2000 rows."""
    s = RunStore(tmp_path)
    ids = [s.start_run(f"s{i}", {}) for i in range(40)]
    for k in range(0, 2000, 100):
        for r in ids:
            s.append(r, rows(k, 100))
    s.close()
    s2 = RunStore(tmp_path, readonly=True)
    for x in s2.list_runs(limit=1000):
        assert x["n_samples"] == 2000 and x["status"] == "stopped"
    assert np.array_equal(s2.samples(ids[17]), np.concatenate([rows(k, 100) for k in range(0, 2000, 100)]))


# ---------------------------------------------------------------- HTTP API

@pytest.fixture
def client(store: RunStore):
    app = FastAPI()
    app.state.store = store
    app.include_router(runs_api.router)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_api_list_get_export(client: TestClient, store: RunStore) -> None:
    r = store.start_run("default", {"controller": "nmpc", "alpha": 0.5})
    data = rows(0, 300)
    store.append(r, data)
    store.record_settings(r, 0.75, {"alpha": 0.2})
    lst = client.get("/api/runs")
    assert lst.status_code == 200
    assert [x["id"] for x in lst.json()] == [r]
    one = lst.json()[0]
    assert one["session"] == "default" and one["settings"]["alpha"] == 0.5 and one["status"] == "running"
    assert one["ended_at"] is None and "rms_error" in one["metrics"]
    store.flush()
    d = client.get(f"/api/runs/{r}").json()
    assert d["settings_history"] == [{"t": 0.75, "settings": {"alpha": 0.2}}]
    assert d["n_samples"] == 300
    e = client.get(f"/api/runs/{r}/export.csv")
    assert e.status_code == 200 and e.headers["content-type"].startswith("text/csv")
    lines = e.text.splitlines()
    assert lines[0] == ",".join(COLUMNS) and len(lines) == 301
    assert np.array_equal(np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]]), data)
    assert client.get("/api/runs", params={"session": "other"}).json() == []
    every = client.get(f"/api/runs/{r}/export.csv", params={"stride": 100}).text.splitlines()
    assert len(every) == 4 and every[1:] == lines[1::100]
    for bad in (0, -1, 10**6, "x"):
        assert client.get(f"/api/runs/{r}/export.csv", params={"stride": bad}).status_code == 422


@pytest.mark.parametrize("path", ["0", "-1", "abc", "1.5", "1e3", str(2**63), "9" * 40, "%00", "..%2f1"])
def test_api_bad_ids(client: TestClient, path: str) -> None:
    for suffix in ("", "/export.csv"):
        resp = client.get(f"/api/runs/{path}{suffix}")
        assert resp.status_code in (404, 422), (path, resp.status_code, resp.text)


def test_api_unknown_id_404(client: TestClient) -> None:
    for url in ("/api/runs/42", "/api/runs/42/export.csv", f"/api/runs/{2**63 - 1}"):
        resp = client.get(url)
        assert resp.status_code == 404 and "no run with id" in resp.json()["detail"]


def test_api_bad_queries(client: TestClient) -> None:
    for q in ({"limit": 0}, {"limit": 10**6}, {"offset": -1}, {"limit": "x"}, {"session": ""}):
        assert client.get("/api/runs", params=q).status_code == 422, q


def test_api_without_store_is_503() -> None:
    app = FastAPI()
    app.include_router(runs_api.router)
    with TestClient(app) as c:
        assert c.get("/api/runs").status_code == 503


def test_api_schema_in_openapi(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert {"/api/runs", "/api/runs/{run_id}", "/api/runs/{run_id}/export.csv"} <= set(spec["paths"])
    assert "RunDetail" in spec["components"]["schemas"]
