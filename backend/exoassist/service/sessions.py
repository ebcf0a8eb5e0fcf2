"""Sessions: settings, pacing to the wall clock, samples, subscribers, limits.

The :class:`SessionManager` lives on the server's event loop.  Its public API (used by the
HTTP routes, the websocket stream and the viser view) is::

    manager.list() -> list[SessionState]            manager.get(id) -> SessionState
    await manager.create(SessionCreate | dict) -> id
    await manager.patch(id, SessionPatch | dict) -> SessionState
    await manager.reset(id) -> SessionState          await manager.step(id) -> SessionState
    await manager.delete(id)                         manager.samples(id) -> (run, k0, rows)
    manager.subscribe(id, listener) / manager.unsubscribe(id, listener)
    manager.loop                                      (the event loop, for other threads)

Every method must be called on ``manager.loop``; from another thread (viser's callbacks) use
``asyncio.run_coroutine_threadsafe(manager.patch(id, {...}), manager.loop).result()``.  A
listener (:class:`Listener`) gets ``on_samples(session_id, buffer)`` after new rows were added
to ``buffer`` (the current :class:`~exoassist.service.buffer.RunBuffer`, ``buffer.end`` is
the next k) and ``on_state(state)`` whenever settings, status or run change.  Callbacks run
on the loop and must return at once (copy what you need; hand it to your own thread).

Pacing: each session has a simulation clock advanced by wall time x speed while it runs;
every ``tick`` (25 ms) each worker is sent the steps that became due for its sessions in one
call.  A session that falls behind catches up at up to 4x its speed; debt beyond 1 s of
wall time is dropped (the real-time factor then shows it).

Live changes: ``alpha`` applies from the next sample; ``controller`` and
``controller_params`` swap the controller and the run goes on (the plant keeps its state;
the new controller starts from its reset); ``trajectory``, ``omega`` (Traj.I) and
``mismatch`` change the prescribed motion or the estimated model, so they **start a new
run** (like a reset).  ``speed`` and ``paused`` never touch the simulation.
"""

from __future__ import annotations

import asyncio
import builtins
import collections
import contextlib
import functools
import logging
import math
import secrets
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from .buffer import RunBuffer
from .config import ServiceConfig
from .engine import Cmd, Result, Worker, WorkerDied, make_worker
from .schema import SessionCreate, SessionPatch, SessionState
from .spec import SimSpec, SpecError, check_controller, force_limits

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

DEFAULT_ID = "default"
#: Catch-up rate limit: at most this many seconds of wall time per tick are stepped at once.
CATCH_UP = 0.1
#: Debt (wall seconds of simulation not yet stepped) beyond this is dropped.
MAX_DEBT = 1.0
#: Least time between two state messages sent only because the controller's counters moved [s].
EVENTS_PERIOD = 1.0


class SessionNotFound(KeyError):
    def __init__(self, sid: str) -> None:
        super().__init__(sid)
        self.sid = sid

    def __str__(self) -> str:
        return f"no session {self.sid[:64]!r}"


class SettingsError(ValueError):
    """A change refused (422); ``field`` names the setting; nothing changed."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class Conflict(RuntimeError):
    """The request does not fit the session's state (409)."""


class LimitReached(RuntimeError):
    """Too many sessions (429)."""


class Listener(Protocol):
    def on_samples(self, session_id: str, buffer: RunBuffer) -> None: ...

    def on_state(self, state: SessionState) -> None: ...


class Recorder(Protocol):
    """What the session engine needs of the run store (:class:`~exoassist.service.store.RunStore`)."""

    def start_run(self, session_id: str, settings: Mapping[str, Any], started_at: float | None = None, *,
                  control_period: float | None = None, F_m_limits: tuple[float, float] | None = None) -> int: ...

    def append(self, run_id: int, rows: FloatArray) -> None: ...

    def record_settings(self, run_id: int, t: float, settings: Mapping[str, Any]) -> None: ...

    def finish(self, run_id: int, metrics: Mapping[str, Any] | None = None, *, ended_at: float | None = None,
               status: Literal["finished", "stopped"] = "finished") -> None: ...


@dataclass(frozen=True)
class Settings:
    """A session's settings (see :class:`~exoassist.service.schema.SessionState` for units)."""

    controller: str
    controller_params: Mapping[str, Any]
    trajectory: str
    omega: float
    alpha: float
    mismatch: Mapping[str, float]
    speed: float
    paused: bool

    def spec(self, config: ServiceConfig) -> SimSpec:
        return SimSpec(self.controller, dict(self.controller_params), self.trajectory, self.omega, self.alpha,
                       dict(self.mismatch), config.control_period)

    def motion_key(self) -> tuple[Any, ...]:
        """What fixes the prescribed motion and the estimated model: a change starts a new run."""
        return (self.trajectory, self.omega if self.trajectory == "I" else None, tuple(sorted(self.mismatch.items())))

    def as_dict(self) -> dict[str, Any]:
        return {"controller": self.controller, "controller_params": dict(self.controller_params),
                "trajectory": self.trajectory, "omega": self.omega, "alpha": self.alpha,
                "mismatch": dict(self.mismatch), "speed": self.speed, "paused": self.paused}


@dataclass
class _Pending:
    cmd: Cmd
    on_result: Callable[[Result], None]
    future: asyncio.Future[Result]


@dataclass
class Session:
    """One simulation and everything the server keeps about it (internal to this module)."""

    id: str
    settings: Settings
    worker: int
    capacity: int
    run: int = 0
    status: Literal["running", "paused", "error"] = "running"
    error: str | None = None
    events: dict[str, float] = field(default_factory=dict)
    buffer: RunBuffer = field(init=False)
    clock: float = 0.0  # simulation time due [s]
    k_sent: int = 0  # steps requested from the worker in this run
    pending: list[_Pending] = field(default_factory=list)
    listeners: set[Listener] = field(default_factory=set)
    last_active: float = field(default_factory=time.monotonic)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    record_id: int | None = None
    events_sent_at: float = 0.0
    events_dirty: bool = False
    compute_s: float = 0.0  # worker time spent stepping [s] (for benchmarks)

    def __post_init__(self) -> None:
        self.buffer = RunBuffer(self.run, self.capacity)

    def state(self, config: ServiceConfig) -> SessionState:
        s = self.settings
        F_m_min, F_m_max = force_limits(s.spec(config))
        control_period = config.control_period
        return SessionState(
            id=self.id, controller=s.controller, trajectory=s.trajectory, omega=s.omega,  # type: ignore[arg-type]
            alpha=s.alpha, controller_params=dict(s.controller_params), mismatch=dict(s.mismatch),
            speed=s.speed, paused=s.paused, t=self.buffer.end * control_period, run=self.run,
            status=self.status, error=self.error, events=dict(self.events),
            F_m_min=F_m_min, F_m_max=F_m_max)


def _settings_from_create(body: SessionCreate) -> Settings:
    try:
        params = check_controller(body.controller, body.controller_params)
    except SpecError as exc:
        raise SettingsError(exc.field, exc.message) from None
    mismatch = {k: float(v) for k, v in body.mismatch.items() if v != 0.0}
    return Settings(body.controller, params, body.trajectory, float(body.omega), float(body.alpha), mismatch,
                    float(body.speed), bool(body.paused))


def _plan(cur: Settings, patch: SessionPatch) -> tuple[Settings, str | None]:
    """The settings after ``patch`` and what the simulation must do: 'build' (a new run),
    'controller' (swap, run goes on), 'alpha', or None."""
    controller = patch.controller if patch.controller is not None else cur.controller
    params: Mapping[str, Any] = cur.controller_params
    if controller != cur.controller or patch.controller_params is not None:
        base = dict(cur.controller_params) if controller == cur.controller else {}
        base.update(patch.controller_params or {})
        try:
            params = check_controller(controller, base)
        except SpecError as exc:
            raise SettingsError(exc.field, exc.message) from None
    mismatch = dict(cur.mismatch)
    for k, v in (patch.mismatch or {}).items():
        if v == 0.0:
            mismatch.pop(k, None)
        else:
            mismatch[k] = float(v)
    new = replace(
        cur, controller=controller, controller_params=params, mismatch=mismatch,
        trajectory=patch.trajectory if patch.trajectory is not None else cur.trajectory,
        omega=float(patch.omega) if patch.omega is not None else cur.omega,
        alpha=float(patch.alpha) if patch.alpha is not None else cur.alpha,
        speed=float(patch.speed) if patch.speed is not None else cur.speed,
        paused=bool(patch.paused) if patch.paused is not None else cur.paused,
    )
    if new.motion_key() != cur.motion_key():
        return new, "build"
    if (new.controller, dict(new.controller_params)) != (cur.controller, dict(cur.controller_params)):
        return new, "controller"
    if new.alpha != cur.alpha:
        return new, "alpha"
    return new, None


def new_session_id() -> str:
    return "s-" + secrets.token_hex(6)


class SessionManager:
    """All sessions of this server; see the module docstring for the public API."""

    def __init__(self, config: ServiceConfig, recorder: Recorder | None = None) -> None:
        self.config = config
        self.recorder = recorder
        self._sessions: dict[str, Session] = {}
        self._by_worker: list[dict[str, Session]] = []
        self._workers: list[Worker] = []
        self._wake: list[asyncio.Event] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._creating = 0
        self._closing = False
        self.loop: asyncio.AbstractEventLoop | None = None
        #: measured by the worker loops, per worker: calls, busy_s (wall time in calls), compute_s (time
        #: the worker spent on the commands), max_call_s, max_compute_s, calls_over_100ms
        self.tick_stats: list[dict[str, float]] = []
        #: event-loop lag [s]: how late a 20 ms sleep wakes up (the last ~1000 samples)
        self.loop_lag: collections.deque[float] = collections.deque(maxlen=1000)

    # ------------------------------------------------------------------ life cycle

    async def start(self) -> None:
        """Start the workers, their stepping loops, the reaper and the ``default`` session."""
        self.loop = asyncio.get_running_loop()
        n = max(1, self.config.workers)
        kind: Literal["process", "thread"] = "process" if self.config.workers > 0 else "thread"
        self._workers = [make_worker(kind) for _ in range(n)]
        await asyncio.gather(*(w.start() for w in self._workers))
        if self.config.warmup:
            await asyncio.gather(*(w.call([Cmd("warmup", alpha=self.config.control_period)]) for w in self._workers))
        self._by_worker = [{} for _ in range(n)]
        self._wake = [asyncio.Event() for _ in range(n)]
        self.tick_stats = [{"calls": 0.0, "busy_s": 0.0, "compute_s": 0.0, "max_call_s": 0.0, "max_compute_s": 0.0,
                            "cpu_s": 0.0, "max_cpu_s": 0.0, "calls_over_100ms": 0.0} for _ in range(n)]
        self._tasks = [asyncio.create_task(self._worker_loop(i), name=f"exoassist-worker-loop-{i}") for i in range(n)]
        self._tasks.append(asyncio.create_task(self._reaper(), name="exoassist-reaper"))
        self._tasks.append(asyncio.create_task(self._lag_monitor(), name="exoassist-lag-monitor"))
        if self.config.default_session:
            from ..control import controller_names

            controller = "nmpc" if "nmpc" in controller_names() else "none"
            await self.create(SessionCreate(controller=controller, trajectory="I", alpha=0.5), sid=DEFAULT_ID)

    async def close(self) -> None:
        """Stop stepping, end every run's record, stop the workers (idempotent)."""
        if self._closing:
            return
        self._closing = True
        for w in self._wake:
            w.set()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        for s in list(self._sessions.values()):
            self._finish_record(s, "stopped")
            for p in s.pending:
                if not p.future.done():
                    p.future.set_exception(Conflict("the server is shutting down"))
        await asyncio.gather(*(w.close() for w in self._workers), return_exceptions=True)

    # ------------------------------------------------------------------ public API

    def list(self) -> builtins.list[SessionState]:
        return [s.state(self.config) for s in self._sessions.values()]

    def get(self, sid: str) -> SessionState:
        s = self._get(sid)
        s.last_active = time.monotonic()
        return s.state(self.config)

    def __contains__(self, sid: object) -> bool:
        return sid in self._sessions

    def __len__(self) -> int:
        return len(self._sessions)

    def worker_pids(self) -> builtins.list[int]:
        return [w.pid for w in self._workers]

    async def create(self, body: SessionCreate | Mapping[str, Any], sid: str | None = None) -> str:
        """A new running session; SettingsError (nothing created) or LimitReached."""
        if not isinstance(body, SessionCreate):
            body = SessionCreate.model_validate(body)
        if len(self._sessions) + self._creating >= self.config.max_sessions:
            raise LimitReached(f"at most {self.config.max_sessions} sessions may exist; delete one first")
        settings = _settings_from_create(body)
        sid = sid or new_session_id()
        if sid in self._sessions:
            raise Conflict(f"session {sid!r} exists")
        wi = min(range(len(self._workers)), key=lambda i: len(self._by_worker[i]))
        s = Session(sid, settings, wi, self.config.backlog_rows, run=1,
                    status="paused" if settings.paused else "running")
        self._creating += 1
        self._by_worker[wi][sid] = s
        try:
            res = await self._submit(s, Cmd("build", sid, settings.spec(self.config)), lambda r: None)
        except BaseException:
            self._by_worker[wi].pop(sid, None)
            raise
        finally:
            self._creating -= 1
        if not res.ok:
            self._by_worker[wi].pop(sid, None)
            raise SettingsError(res.field or "controller", res.error or "cannot be simulated")
        s.events = res.events
        self._sessions[sid] = s
        self._start_record(s)
        return sid

    async def patch(self, sid: str, changes: SessionPatch | Mapping[str, Any]) -> SessionState:
        """Apply ``changes``; SettingsError if refused (then nothing changed)."""
        patch = changes if isinstance(changes, SessionPatch) else SessionPatch.model_validate(changes)
        s = self._get(sid)
        s.last_active = time.monotonic()
        async with s.lock:
            new, mode = _plan(s.settings, patch)
            if mode is not None:
                spec = new.spec(self.config)
                cmd = {"build": Cmd("build", sid, spec), "controller": Cmd("controller", sid, spec),
                       "alpha": Cmd("alpha", sid, alpha=new.alpha)}[mode]

                applied: list[SessionState] = []

                def apply(res: Result) -> None:
                    if res.ok:
                        self._apply_settings(s, new, new_run=mode == "build", events=res.events)
                        # t here is the first sample with the new settings (the due steps that
                        # follow in the same worker call come after it)
                        applied.append(s.state(self.config))

                res = await self._submit(s, cmd, apply)
                if not res.ok:
                    if res.fatal:
                        self._fail(s, res.error or "failed")
                        raise Conflict(f"the session's simulation is gone ({res.error}); reset it")
                    raise SettingsError(res.field or "controller", res.error or "refused")
                if applied:
                    return applied[0]
            elif new != s.settings:
                self._apply_settings(s, new, new_run=False, events=None)
            return s.state(self.config)

    async def reset(self, sid: str) -> SessionState:
        """Start a new run at t = 0 (clears an error)."""
        s = self._get(sid)
        s.last_active = time.monotonic()
        async with s.lock:
            def apply(res: Result) -> None:
                if res.ok:
                    self._apply_settings(s, s.settings, new_run=True, events=res.events)
                else:
                    self._fail(s, res.error or "reset failed")

            res = await self._submit(s, Cmd("reset", sid, s.settings.spec(self.config)), apply)
            if not res.ok:
                raise Conflict(f"reset failed: {res.error}")
            return s.state(self.config)

    async def step(self, sid: str) -> SessionState:
        """One control period of a paused session (409 if it runs or is in error)."""
        s = self._get(sid)
        s.last_active = time.monotonic()
        async with s.lock:
            if not s.settings.paused:
                raise Conflict("the session is running; pause it first (paused: true)")
            if s.status == "error":
                raise Conflict(f"the session stopped after an error ({s.error}); reset it")
            s.k_sent += 1
            s.clock = s.k_sent * self.config.control_period
            await self._submit(s, Cmd("step", sid, n=1), lambda r: self._take_rows(s, r))
            return s.state(self.config)

    async def delete(self, sid: str) -> None:
        s = self._get(sid)
        if sid == DEFAULT_ID:
            raise Conflict("the shared 'default' session cannot be deleted (reset it instead)")
        await self._remove(s)

    def samples(self, sid: str) -> tuple[int, int, FloatArray]:
        """(run, k of the first row, rows) held in memory for the current run (the last ``backlog`` s)."""
        s = self._get(sid)
        return s.run, s.buffer.start, s.buffer.all()

    def record_id(self, sid: str) -> int | None:
        """The run store's id of the session's current run (None if not recorded)."""
        return self._get(sid).record_id

    def subscribe(self, sid: str, listener: Listener) -> None:
        s = self._get(sid)
        s.listeners.add(listener)
        s.last_active = time.monotonic()

    def unsubscribe(self, sid: str, listener: Listener) -> None:
        s = self._sessions.get(sid)
        if s is not None:
            s.listeners.discard(listener)
            s.last_active = time.monotonic()

    def buffer(self, sid: str) -> RunBuffer:
        """The current run's buffer (for stream readers)."""
        return self._get(sid).buffer

    # ------------------------------------------------------------------ internals

    def _get(self, sid: str) -> Session:
        s = self._sessions.get(sid) if isinstance(sid, str) else None
        if s is None:
            raise SessionNotFound(str(sid))
        return s

    def _submit(self, s: Session, cmd: Cmd, on_result: Callable[[Result], None]) -> asyncio.Future[Result]:
        if self._closing:
            raise Conflict("the server is shutting down")
        fut: asyncio.Future[Result] = asyncio.get_running_loop().create_future()
        s.pending.append(_Pending(cmd, on_result, fut))
        self._wake[s.worker].set()
        return fut

    def _apply_settings(self, s: Session, new: Settings, *, new_run: bool, events: dict[str, float] | None) -> None:
        old = s.settings
        s.settings = new
        if events is not None:
            s.events = events
        if new_run:
            self._finish_record(s)
            s.buffer.closed = True
            s.run += 1
            s.buffer = RunBuffer(s.run, s.capacity)
            s.clock = 0.0
            s.k_sent = 0
            s.error = None
            s.status = "paused" if new.paused else "running"
            self._start_record(s)
            self._notify_samples(s)
        else:
            if s.status != "error":
                s.status = "paused" if new.paused else "running"
            if s.record_id is not None and self.recorder is not None:
                changed = {k: v for k, v in new.as_dict().items() if old.as_dict()[k] != v}
                with contextlib.suppress(Exception):
                    self.recorder.record_settings(s.record_id, s.buffer.end * self.config.control_period, changed)
        self._notify_state(s)

    def _fail(self, s: Session, message: str) -> None:
        if s.status == "error" and s.error == message:
            return
        s.status = "error"
        s.error = message[:2000]
        log.warning("session %s stopped: %s", s.id, message)
        self._notify_state(s)

    def _take_rows(self, s: Session, res: Result) -> None:
        s.compute_s += res.compute_s
        rows = res.rows
        if rows is not None and rows.shape[0]:
            if not np.all(np.isfinite(rows)):  # never stream a non-finite value
                good = np.isfinite(rows).all(axis=1)
                rows = rows[: int(np.argmin(good))] if not good.all() else rows
                res.fatal, res.error = True, res.error or "simulation produced a non-finite value"
            s.buffer.append(rows)
            if s.record_id is not None and self.recorder is not None:
                try:
                    self.recorder.append(s.record_id, rows)
                except Exception as exc:  # a recording problem must not stop the simulation
                    log.error("session %s: recording failed: %s", s.id, exc)
            self._notify_samples(s)
        if res.events and res.events != s.events:
            s.events = res.events
            s.events_dirty = True
        if res.fatal:
            self._fail(s, res.error or "simulation failed")
        elif s.events_dirty and time.monotonic() - s.events_sent_at >= EVENTS_PERIOD:
            self._notify_state(s)

    def _notify_samples(self, s: Session) -> None:
        for listener in list(s.listeners):
            try:
                listener.on_samples(s.id, s.buffer)
            except Exception:
                log.exception("listener failed on samples of %s", s.id)

    def _notify_state(self, s: Session) -> None:
        s.events_sent_at = time.monotonic()
        s.events_dirty = False
        state = s.state(self.config)
        for listener in list(s.listeners):
            try:
                listener.on_state(state)
            except Exception:
                log.exception("listener failed on state of %s", s.id)

    def _start_record(self, s: Session) -> None:
        if self.recorder is None:
            return
        try:
            s.record_id = self.recorder.start_run(
                s.id, {**s.settings.as_dict(), "run": s.run, "control_period": self.config.control_period},
                control_period=self.config.control_period,
                F_m_limits=force_limits(s.settings.spec(self.config)))
        except Exception as exc:
            s.record_id = None
            log.error("session %s: cannot record run %d: %s", s.id, s.run, exc)

    def _finish_record(self, s: Session, status: Literal["finished", "stopped"] = "finished") -> None:
        """End the record of the current run: finished (reset, new run, delete) or stopped (shutdown)."""
        if self.recorder is None or s.record_id is None:
            return
        rid, s.record_id = s.record_id, None
        try:
            self.recorder.finish(rid, {f"events.{k}": v for k, v in s.events.items()}, status=status)
        except Exception as exc:
            log.error("session %s: cannot finish record %d: %s", s.id, rid, exc)

    async def _remove(self, s: Session) -> None:
        self._sessions.pop(s.id, None)
        self._finish_record(s)
        s.buffer.closed = True
        s.status = "error"
        s.error = "session deleted"
        self._notify_state(s)
        s.listeners.clear()
        with contextlib.suppress(Exception):
            await self._submit(s, Cmd("remove", s.id), lambda r: None)
        self._by_worker[s.worker].pop(s.id, None)

    def _due_steps(self, s: Session, dt: float) -> int:
        T = self.config.control_period
        speed = s.settings.speed
        s.clock += dt * speed
        due = math.floor(s.clock / T + 1e-9) - s.k_sent
        cap = max(1, math.ceil(speed * CATCH_UP / T))
        if due * T > speed * MAX_DEBT:  # hopelessly behind: drop the debt
            s.clock = (s.k_sent + cap) * T
            due = cap
        return max(0, min(due, cap))

    async def _worker_loop(self, wi: int) -> None:
        loop = asyncio.get_running_loop()
        wake = self._wake[wi]
        stats = self.tick_stats[wi]
        last = loop.time()
        tick = self.config.tick
        while not self._closing:
            t0 = loop.time()
            dt, last = t0 - last, t0
            cmds: builtins.list[Cmd] = []
            sinks: builtins.list[tuple[Session, Callable[[Result], None], asyncio.Future[Result] | None]] = []
            for s in list(self._by_worker[wi].values()):
                if s.pending:
                    new_run = False
                    for p in s.pending:
                        cmds.append(p.cmd)
                        sinks.append((s, p.on_result, p.future))
                        new_run = new_run or p.cmd.kind in ("build", "reset", "remove")
                    s.pending = []
                    if new_run:
                        continue  # the sample count restarts if it succeeds: step from the next tick
                    # alpha / controller changes apply first; the due steps follow in this same call
                if s.status != "running" or s.settings.paused or s.id not in self._sessions:
                    continue
                n = self._due_steps(s, dt)
                if n:
                    s.k_sent += n
                    cmds.append(Cmd("step", s.id, n=n))
                    sinks.append((s, functools.partial(self._take_rows, s), None))
            if cmds:
                try:
                    results = await asyncio.wait_for(self._workers[wi].call(cmds), self.config.worker_timeout)
                except WorkerDied as exc:
                    await self._worker_died(wi, str(exc), sinks)
                    continue
                except TimeoutError:  # a hung solver: the worker is killed and started again
                    await self._worker_died(wi, f"worker process {self._workers[wi].pid} did not answer within "
                                                f"{self.config.worker_timeout:g} s and was stopped", sinks)
                    continue
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # never let one bad batch stop the stepping
                    log.exception("worker %d call failed", wi)
                    for _, _, fut in sinks:
                        if fut is not None and not fut.done():
                            fut.set_exception(Conflict(f"internal error: {exc}"))
                    continue
                elapsed = loop.time() - t0
                compute = sum(r.compute_s for r in results)
                cpu = sum(r.cpu_s for r in results)
                stats["cpu_s"] += cpu
                stats["max_cpu_s"] = max(stats["max_cpu_s"], cpu)
                stats["calls"] += 1
                stats["busy_s"] += elapsed
                stats["compute_s"] += compute
                stats["max_call_s"] = max(stats["max_call_s"], elapsed)
                stats["max_compute_s"] = max(stats["max_compute_s"], compute)
                stats["calls_over_100ms"] += elapsed > 0.1
                for (s, on_result, fut), res in zip(sinks, results, strict=True):
                    try:
                        on_result(res)
                    except Exception:
                        log.exception("applying a result for %s failed", s.id)
                    if fut is not None and not fut.done():
                        fut.set_result(res)
            wait = t0 + tick - loop.time()
            if wait > 0 and not wake.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), wait)
            else:
                await asyncio.sleep(0)
            wake.clear()

    async def _worker_died(self, wi: int, why: str, sinks: builtins.list[Any]) -> None:
        log.error("%s; restarting it", why)
        for _, _, fut in sinks:
            if fut is not None and not fut.done():
                fut.set_exception(Conflict(f"{why}; try again"))
        for s in self._by_worker[wi].values():
            self._fail(s, f"{why}; reset the session to start it again")
        with contextlib.suppress(Exception):
            await self._workers[wi].close()
        kind: Literal["process", "thread"] = "process" if self.config.workers > 0 else "thread"
        w = make_worker(kind)
        try:
            await w.start()
        except Exception:
            log.exception("cannot restart worker %d", wi)
            await asyncio.sleep(1.0)
        self._workers[wi] = w

    async def _lag_monitor(self, period: float = 0.02) -> None:
        loop = asyncio.get_running_loop()
        while not self._closing:
            t0 = loop.time()
            await asyncio.sleep(period)
            self.loop_lag.append(max(0.0, loop.time() - t0 - period))

    def stats(self) -> dict[str, Any]:
        """Engine counters (for GET /api/stats and benchmarks)."""
        lag = np.asarray(self.loop_lag) if self.loop_lag else np.zeros(1)
        return {
            "sessions": len(self._sessions),
            "listeners": sum(len(s.listeners) for s in self._sessions.values()),
            "workers": [{"pid": w.pid, "sessions": len(self._by_worker[i]), **self.tick_stats[i]}
                        for i, w in enumerate(self._workers)],
            "loop_lag_ms": {"p50": 1e3 * float(np.percentile(lag, 50)), "p99": 1e3 * float(np.percentile(lag, 99)),
                            "max": 1e3 * float(lag.max())},
        }

    async def _reaper(self) -> None:
        timeout = self.config.idle_timeout
        period = min(30.0, max(0.5, timeout / 4))
        while not self._closing:
            await asyncio.sleep(period)
            now = time.monotonic()
            for s in list(self._sessions.values()):
                if s.id == DEFAULT_ID:
                    continue
                if s.listeners:
                    s.last_active = now
                elif now - s.last_active > timeout:
                    log.info("session %s idle for %.0f s: removed", s.id, now - s.last_active)
                    await self._remove(s)
