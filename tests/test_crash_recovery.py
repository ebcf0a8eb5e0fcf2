"""Recorded runs survive a crash: a real process records real simulations into a temporary
EXOASSIST_DATA at real-time pace, is killed with SIGKILL, and after a restart every run is
listed with contiguous samples up to at most ~1 s before the kill.  SIGTERM: everything flushed.

Two recording processes: the real ``exoassist serve`` on a free loopback port (the issue's
test: sessions created, changed and reset through the API, the server killed, restarted, its
``GET /api/runs`` checked), and a small driver of the store alone that reports every hand-over
so the loss can be measured exactly.

The driver is this file run as a script (``python test_crash_recovery.py drive``):
sessions of :class:`~exoassist.sim.simulation.Simulation` stepped in 25 ms ticks paced to the
wall clock, each tick's rows appended to a :class:`~exoassist.service.store.RunStore`, a
settings change and a reset (which finishes a run and starts the next) along the way.  After
each append it prints ``rows <run> <n_total> <unix time>``, so the test knows exactly what
had been handed to the store, and when, before the kill.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

T = 0.005  # control period [s]
TICK = 0.025  # s of simulation per append
#: The issue's promise: samples complete up to at most about 1 s before the kill.
MAX_LOSS = 1.0


# ---------------------------------------------------------------- the recording process

def drive() -> int:
    from exoassist.control.base import make_controller
    from exoassist.model.params import default_parameters
    from exoassist.model.trajectory import builtin_trajectory
    from exoassist.service.store import RunStore
    from exoassist.sim.simulation import Simulation, SimulationConfig

    params = default_parameters()
    store = RunStore()  # $EXOASSIST_DATA
    out = sys.stdout

    def say(*words: object) -> None:
        out.write(" ".join(map(str, words)) + "\n")
        out.flush()

    sessions = []
    for name, traj in (("default", "I"), ("s2", "II"), ("s3", "III")):
        sim = Simulation(SimulationConfig(params, builtin_trajectory(traj), alpha=0.5, control_period=T),
                         make_controller("none"))
        sim.setup(check_duration=60.0)
        settings = {"controller": "none", "trajectory": traj, "alpha": 0.5, "control_period": T}
        run = store.start_run(name, settings, F_m_limits=(params.F_m_min, params.F_m_max))
        say("start", run, name)
        sessions.append({"name": name, "sim": sim, "run": run, "n": 0, "settings": settings})

    stop = []
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.append(signum))
    say("ready")
    t0 = time.monotonic()
    tick = 0
    while not stop:
        tick += 1
        for s in sessions:
            sim = s["sim"]
            rows = np.array([sim.make_step() for _ in range(round(TICK / T))])
            store.append(s["run"], rows)
            s["n"] += rows.shape[0]
            say("rows", s["run"], s["n"], repr(time.time()))
        if tick == 40:  # 1 s: a settings change in the first session
            s = sessions[0]
            s["sim"].set_alpha(0.2)
            store.record_settings(s["run"], s["sim"].t, {"alpha": 0.2})
            say("settings", s["run"], s["sim"].t)
        if tick == 60:  # 1.5 s: a reset of the second session ends its run and starts another
            s = sessions[1]
            store.finish(s["run"], {"resets": 1})
            say("finished", s["run"], s["n"])
            s["sim"].reset()
            s["run"], s["n"] = store.start_run(s["name"], s["settings"]), 0
            say("start", s["run"], s["name"])
        delay = t0 + tick * TICK - time.monotonic()  # real-time pace
        if delay > 0:
            time.sleep(delay)
    store.close()  # SIGTERM: flush, end the open runs as "stopped"
    say("closed", *(f"{s['run']}:{s['n']}" for s in sessions))
    return 0


# ---------------------------------------------------------------- the test side

class Recorder:
    """Runs the driver and keeps every line it prints, stamped on arrival."""

    def __init__(self, data: Path) -> None:
        env = {**os.environ, "EXOASSIST_DATA": str(data), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, __file__, "drive"], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[list[str]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.split())

    def wait_for(self, pred, timeout: float = 60.0) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout
        while not any(pred(ln) for ln in list(self.lines)):
            if self.proc.poll() is not None:
                raise AssertionError(f"driver exited {self.proc.returncode}: {self.proc.stderr.read()}")  # type: ignore[union-attr]
            if time.monotonic() > deadline:
                raise AssertionError("driver too slow")
            time.sleep(0.02)

    def finish(self) -> None:
        self.proc.wait(timeout=30)
        self._reader.join(timeout=10)

    def runs(self) -> dict[int, str]:
        return {int(ln[1]): ln[2] for ln in self.lines if ln[0] == "start"}

    def progress(self, run: int) -> list[tuple[int, float]]:
        """(rows handed to the store so far, unix time) after each append of ``run``."""
        return [(int(ln[2]), float(ln[3])) for ln in self.lines if ln[0] == "rows" and int(ln[1]) == run]


def _check_samples(samples: np.ndarray, run: int) -> None:
    n = samples.shape[0]
    assert np.all(np.isfinite(samples)), f"run {run}: non-finite sample stored"
    assert np.all(np.diff(samples[:, 0]) > 0), f"run {run}: t not strictly increasing"
    # contiguous: row k is t = k T (the simulation computes t the same way), no gap, no repeat
    assert np.array_equal(samples[:, 0], np.arange(n) * T), f"run {run}: samples not contiguous"


def test_kill_9_loses_at_most_one_second(tmp_path: Path) -> None:
    from exoassist.service.store import RunStore, compute_metrics

    rec = Recorder(tmp_path)
    rec.wait_for(lambda ln: ln[0] == "ready")
    rec.wait_for(lambda ln: ln[0] == "start" and ln[2] == "s2" and len(rec.runs()) == 4)  # after the reset
    time.sleep(1.5)  # the new run records for a while
    t_kill = time.time()
    os.kill(rec.proc.pid, signal.SIGKILL)
    rec.finish()
    assert rec.proc.returncode == -signal.SIGKILL

    store = RunStore(tmp_path)  # the restart: recovery marks the dead process's runs interrupted
    try:
        listed = {r["id"]: r for r in store.list_runs()}
        started = rec.runs()
        assert set(listed) == set(started), "every run is listed"
        finished = {int(ln[1]) for ln in rec.lines if ln[0] == "finished"}
        assert len(finished) == 1
        worst = 0.0
        for run, session in started.items():
            info = listed[run]
            assert info["session"] == session
            samples = store.samples(run)
            _check_samples(samples, run)
            n = samples.shape[0]
            assert info["n_samples"] == n
            progress = rec.progress(run)
            # never more than was handed over, and everything handed over >= 1 s before the kill
            assert n <= progress[-1][0]
            due = max((k for k, w in progress if w <= t_kill - MAX_LOSS), default=0)
            assert n >= due, f"run {run}: {n} samples stored, {due} were handed over > {MAX_LOSS} s before the kill"
            if run in finished:
                assert info["status"] == "finished" and info["ended_at"] is not None
                assert n == progress[-1][0] and info["metrics"]["resets"] == 1
            else:
                assert info["status"] == "interrupted" and info["ended_at"] is None
                # how long before the kill the last stored sample was handed over
                handed = next(w for k, w in progress if k >= n) if n else progress[0][1]
                worst = max(worst, t_kill - handed)
            # the metrics match exactly the samples that survived
            want = compute_metrics(samples, T)
            for key in ("n_samples", "rms_error", "ise", "max_abs_F_m", "rms_tau_h"):
                assert info["metrics"][key] == pytest.approx(want[key], rel=1e-9), (run, key)
            if run in (1, 2, 3):  # the first runs were started with the force limits
                assert "saturated_fraction" in info["metrics"]
        first = min(started)
        history = store.settings_history(first)
        assert history == [{"t": pytest.approx(1.0), "settings": {"alpha": 0.2}}]
        print(f"\nkill -9: at most {worst:.3f} s of samples lost before the kill")
        assert worst <= MAX_LOSS
        # recording carries on in the restarted store
        new = store.start_run("default", {})
        assert new > max(started)
    finally:
        store.close()


def test_sigterm_flushes_everything(tmp_path: Path) -> None:
    from exoassist.service.store import RunStore

    rec = Recorder(tmp_path)
    rec.wait_for(lambda ln: ln[0] == "rows" and int(ln[2]) >= 200)  # 1 s of samples
    os.kill(rec.proc.pid, signal.SIGTERM)
    rec.finish()
    assert rec.proc.returncode == 0, rec.proc.stderr.read()  # type: ignore[union-attr]
    closed = next(ln for ln in rec.lines if ln[0] == "closed")
    final = {int(a): int(b) for a, b in (w.split(":") for w in closed[1:])}
    store = RunStore(tmp_path, readonly=True)
    listed = {r["id"]: r for r in store.list_runs()}
    assert set(listed) == set(rec.runs())
    for run, n in final.items():
        assert listed[run]["status"] == "stopped" and listed[run]["ended_at"] is not None
        samples = store.samples(run)
        _check_samples(samples, run)
        assert samples.shape[0] == n == listed[run]["n_samples"], "every sample handed over is stored"
        assert n >= 200


# ---------------------------------------------------------------- the real server

EXOASSIST = Path(sys.executable).with_name("exoassist")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class Server:
    """``exoassist serve`` on a free loopback port, recording into ``data``, in its own process group."""

    def __init__(self, data: Path, log: Path) -> None:
        import httpx

        self.port = _free_port()
        env = {**os.environ, "EXOASSIST_DATA": str(data)}
        env.pop("EXOASSIST_TOKEN", None)
        self.log = log.open("ab")
        self.proc = subprocess.Popen(
            [str(EXOASSIST), "serve", "--host", "127.0.0.1", "--port", str(self.port), "--no-viser",
             "--workers", "1", "--log-level", "warning"],
            env=env, cwd=data.parent, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=10.0)
        deadline = time.monotonic() + 90
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"exoassist serve exited {self.proc.returncode}: {log.read_text()[-2000:]}")
            try:
                if self.http.get("/api/health").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError("exoassist serve did not come up")
            time.sleep(0.1)

    def cleanup(self) -> None:
        """Whatever is left of the server's process group (its stepping workers) after a kill."""
        self.http.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)
        self.log.close()


def _poll_sessions(server: Server, sessions: list[str], seconds: float) -> list[tuple[float, str, int, float]]:
    """(unix time after the answer, session, its run number, its t [s]) every ~50 ms."""
    seen = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for sid in sessions:
            st = server.http.get(f"/api/sessions/{sid}").json()
            seen.append((time.time(), sid, int(st["run"]), float(st["t"])))
        time.sleep(0.05)
    return seen


def test_kill_9_of_exoassist_serve_and_restart(tmp_path: Path) -> None:
    """The issue's test, on the real server."""
    from exoassist.service.store import RunStore, compute_metrics

    data = tmp_path / "data"
    server = Server(data, tmp_path / "serve.log")
    try:
        http = server.http
        a = http.post("/api/sessions", json={"controller": "pid", "trajectory": "III", "alpha": 0.5})
        b = http.post("/api/sessions", json={"controller": "none", "trajectory": "II", "alpha": 0.3})
        assert a.status_code == b.status_code == 201, (a.text, b.text)
        sessions = ["default", a.json()["id"], b.json()["id"]]
        polls = _poll_sessions(server, sessions, 1.0)
        assert http.patch(f"/api/sessions/{sessions[1]}", json={"alpha": 0.2}).status_code == 200
        assert http.post(f"/api/sessions/{sessions[2]}/reset").status_code == 200  # ends a run, starts the next
        polls += _poll_sessions(server, sessions, 0.5)
        before = {r["id"]: r for r in http.get("/api/runs").json()}  # (a read commits what is queued)
        polls += _poll_sessions(server, sessions, 2.5)  # then only the writer's own commits
        t_kill = time.time()
        os.kill(server.proc.pid, signal.SIGKILL)
        server.proc.wait(timeout=10)
        assert server.proc.returncode == -signal.SIGKILL
    finally:
        server.cleanup()

    # restart the server on the same data: every run is listed
    server = Server(data, tmp_path / "serve.log")
    try:
        after = {r["id"]: r for r in server.http.get("/api/runs", params={"limit": 1000}).json()}
        old = {i: r for i, r in after.items() if r["started_at"] < t_kill}
        assert set(before) <= set(old), "every run recorded before the kill is listed after the restart"
        by_session_run = {(r["session"], r["settings"]["run"]): i for i, r in old.items()}
        for sid in sessions:
            assert any(s == sid for s, _ in by_session_run), f"session {sid} has no recorded run"
        reset_run = by_session_run[(sessions[2], 1)]
        assert old[reset_run]["status"] == "finished" and old[reset_run]["ended_at"] is not None
        csv_text = server.http.get(f"/api/runs/{reset_run}/export.csv").text
        # the restarted server records on; a SIGTERM then flushes every sample
        polls2 = _poll_sessions(server, ["default"], 1.0)
        server.proc.send_signal(signal.SIGTERM)
        assert server.proc.wait(timeout=30) == 0, "clean shutdown on SIGTERM"
    finally:
        server.cleanup()

    store = RunStore(data, readonly=True)
    worst = 0.0
    for run_id, info in old.items():
        samples = store.samples(run_id)
        T = info["settings"]["control_period"]
        n = samples.shape[0]
        assert np.all(np.isfinite(samples))
        assert np.array_equal(samples[:, 0], np.arange(n) * T), f"run {run_id}: samples not contiguous"
        assert store.get_run(run_id)["n_samples"] == n
        if run_id != reset_run:
            assert info["status"] == "interrupted" and info["ended_at"] is None
        want = compute_metrics(samples, T)
        for key in ("n_samples", "rms_error", "ise", "max_abs_F_m", "rms_tau_h"):
            assert info["metrics"][key] == pytest.approx(want[key], rel=1e-9), (run_id, key)
        # every sample the session had made >= 1 s before the kill is stored
        key = (info["session"], info["settings"]["run"])
        mine = [(w, t) for w, sid, run, t in polls if (sid, run) == key]
        due = max((t for w, t in mine if w <= t_kill - MAX_LOSS), default=0.0)
        assert n >= round(due / T), f"run {run_id}: {n} samples stored, {round(due / T)} made > 1 s before the kill"
        if info["status"] == "interrupted" and mine:
            made = next((w for w, t in mine if round(t / T) >= n), t_kill)  # when the session had made them
            worst = max(worst, t_kill - made)
    lines = csv_text.splitlines()
    assert lines[0] == "t,phi,dphi,ddphi,y_m,dy_m,F_m,F_s,F_sr,error,tau_req,tau_e,tau_h"
    assert np.array_equal(np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]]),
                          store.samples(reset_run))
    history = store.settings_history(by_session_run[(sessions[1], 1)])
    assert [h["settings"] for h in history] == [{"alpha": 0.2}]
    new = [r for r in store.list_runs() if r["started_at"] > t_kill]
    assert [r["session"] for r in new] == ["default"]
    assert new[0]["status"] in ("finished", "stopped") and new[0]["ended_at"] is not None
    T = new[0]["settings"]["control_period"]
    n_new = store.samples(new[0]["id"]).shape[0]
    assert n_new >= round(polls2[-1][3] / T) > 0, "every sample made before the SIGTERM is stored"
    print(f"\nexoassist serve, kill -9: at most ~{worst:.2f} s of samples lost before the kill")


if __name__ == "__main__":
    if sys.argv[1:] == ["drive"]:
        sys.exit(drive())
    sys.exit(f"usage: {sys.argv[0]} drive")
