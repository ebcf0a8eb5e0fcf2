"""Where simulations are stepped: worker processes (or one thread), never the event loop.

This module holds the one choice of how solver work leaves the event loop.  A
:class:`WorkerCore` owns the :class:`~exoassist.sim.Simulation` objects of the sessions
assigned to it and executes lists of :class:`Cmd` in order.  It runs either

* in a worker **process** (:class:`ProcessWorker`, the default: one per core, so stepping
  many NMPC sessions is not serialized by the GIL), talking over a socket pair, or
* in a **thread** of the server process (:class:`ThreadWorker`, ``workers = 0``: cheap to
  start, for tests and tiny deployments).

Both expose ``await call(cmds) -> results``; each worker has at most one call in flight, so
commands for a session are applied in the order they were sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from ..sim import Simulation, SimulationError
from ..sim.columns import COLUMNS
from .spec import SimSpec, SpecError, build_simulation, swap_controller, warm_up

FloatArray = NDArray[np.float64]
CmdKind = Literal["build", "controller", "alpha", "reset", "step", "remove", "ping", "warmup"]


class WorkerDied(RuntimeError):
    """The worker process ended (crashed or was killed); its sessions are lost."""


@dataclass(frozen=True)
class Cmd:
    """One instruction for a session's simulation.

    build: new Simulation from ``spec`` (a new run; the old one stays if this fails);
    controller: new controller for ``spec`` and its alpha, the run goes on; alpha: set alpha;
    reset: back to t = 0 (built from ``spec`` if the worker lost it); step: ``n`` periods;
    remove: forget the session; ping: nothing (start-up check); warmup: build every
    controller once (``alpha`` holds the control period) so later builds are quick.
    """

    kind: CmdKind
    sid: str = ""
    spec: SimSpec | None = None
    n: int = 0
    alpha: float = 0.0


@dataclass
class Result:
    """What a Cmd did.  ok False + field: a refused setting (nothing changed); fatal: the
    session's simulation failed and is stopped.  rows: the samples a step made, in order."""

    ok: bool = True
    rows: FloatArray | None = None
    k: int = 0
    events: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    field: str | None = None
    fatal: bool = False
    compute_s: float = 0.0  # wall time the worker spent on the command [s]
    cpu_s: float = 0.0  # CPU time of it [s] (less than compute_s when the OS ran something else)


def _events(sim: Simulation) -> dict[str, float]:
    try:
        raw = sim.controller.stats()
    except Exception:  # a controller's counters must never stop the stepping
        return {}
    out: dict[str, float] = {}
    for key, v in list(raw.items())[:64]:
        if isinstance(v, (bool, int, float)) and math.isfinite(float(v)) and abs(float(v)) <= 1e15:
            out[str(key)[:64]] = float(v)
    return out


class WorkerCore:
    """The simulations of one worker and the command interpreter (synchronous)."""

    def __init__(self) -> None:
        self.sims: dict[str, Simulation] = {}
        self.broken: set[str] = set()

    def handle(self, cmds: list[Cmd]) -> list[Result]:
        return [self._one(c) for c in cmds]

    def _one(self, c: Cmd) -> Result:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        try:
            res = self._dispatch(c)
        except SpecError as exc:
            res = Result(ok=False, error=exc.message, field=exc.field)
        except Exception as exc:  # a bug in a controller or the model: refuse, do not die
            res = Result(ok=False, error=f"{type(exc).__name__}: {exc}", field=None)
            traceback.print_exc()
        res.compute_s = time.perf_counter() - t0
        res.cpu_s = time.thread_time() - c0
        return res

    def _dispatch(self, c: Cmd) -> Result:
        if c.kind == "ping":
            return Result(events={"pid": float(os.getpid())})
        if c.kind == "warmup":
            return Result(events={"seconds": warm_up(c.alpha)})
        if c.kind == "remove":
            self.sims.pop(c.sid, None)
            self.broken.discard(c.sid)
            return Result()
        if c.kind == "build":
            assert c.spec is not None
            built = build_simulation(c.spec)
            self.sims[c.sid] = built
            self.broken.discard(c.sid)
            return Result(k=0, events=_events(built))
        sim = self.sims.get(c.sid)
        if c.kind == "reset":
            if sim is None:
                assert c.spec is not None
                sim = self.sims[c.sid] = build_simulation(c.spec)
            else:
                sim.reset()
            self.broken.discard(c.sid)
            return Result(k=0, events=_events(sim))
        if sim is None:
            return Result(ok=False, fatal=True, error="this worker has no simulation for the session; reset it")
        if c.kind == "controller":
            assert c.spec is not None
            swap_controller(sim, c.spec)
            sim.set_alpha(c.spec.alpha)
            return Result(k=sim.k, events=_events(sim))
        if c.kind == "alpha":
            sim.set_alpha(c.alpha)
            return Result(k=sim.k, events=_events(sim))
        if c.kind == "step":
            return self._step(c.sid, sim, c.n)
        raise ValueError(f"unknown command {c.kind!r}")

    def _step(self, sid: str, sim: Simulation, n: int) -> Result:
        if sid in self.broken:
            return Result(ok=False, fatal=True, error="the simulation stopped after an error; reset it")
        out = np.empty((n, len(COLUMNS)))
        i = 0
        error: str | None = None
        try:
            for i in range(n):
                out[i] = sim.make_step()
            i = n
        except SimulationError as exc:
            error = f"simulation diverged: {exc}"
        except Exception as exc:
            error = f"controller or plant failed: {type(exc).__name__}: {exc}"
        rows = out[:i]
        if error is None and not np.all(np.isfinite(rows)):
            error = "simulation produced a non-finite value"
            rows = rows[: int(np.argmax(~np.isfinite(rows).all(axis=1)))]
        if error is not None:
            self.broken.add(sid)
            return Result(ok=False, rows=rows, k=sim.k, events=_events(sim), error=error, fatal=True)
        return Result(rows=rows, k=sim.k, events=_events(sim))


class Worker(Protocol):
    """A place where sessions are stepped."""

    async def start(self) -> None: ...

    async def call(self, cmds: list[Cmd]) -> list[Result]: ...

    async def close(self) -> None: ...

    @property
    def pid(self) -> int: ...


class ThreadWorker:
    """A WorkerCore in one executor thread of this process (the GIL is shared)."""

    def __init__(self) -> None:
        self.core = WorkerCore()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="exoassist-step")

    async def start(self) -> None:
        await self.call([Cmd("ping")])

    async def call(self, cmds: list[Cmd]) -> list[Result]:
        return await asyncio.get_running_loop().run_in_executor(self._pool, self.core.handle, cmds)

    async def close(self) -> None:
        # waited for in another thread: a step that hangs must not block the event loop
        pool = self._pool
        await asyncio.get_running_loop().run_in_executor(None, lambda: pool.shutdown(wait=True, cancel_futures=True))

    @property
    def pid(self) -> int:
        return os.getpid()


#: Frame header on the worker socket: the pickle's length in bytes.
_HEADER = struct.Struct("!Q")


def _pack(obj: object) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(data)) + data


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:])
        if k == 0:
            raise EOFError("the peer closed the socket")
        got += k
    return bytes(buf)


def _worker_main(sock: socket.socket) -> None:
    """Body of a worker process: execute command lists until told to exit or the socket closes."""
    # The server process decides when we stop (it sends None or closes the socket): a SIGINT or
    # SIGTERM sent to the whole process group (Ctrl-C, `timeout`, a container stop) must not
    # kill the worker before the server has flushed every run's record.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from ..control import controller_names

    controller_names()  # import every controller once, before the first session
    core = WorkerCore()
    sock.setblocking(True)
    while True:
        try:
            (n,) = _HEADER.unpack(_recv_exact(sock, _HEADER.size))
            cmds = pickle.loads(_recv_exact(sock, n))
        except (EOFError, OSError):
            break
        if cmds is None:
            break
        try:
            sock.sendall(_pack(core.handle(cmds)))
        except OSError:
            break


class ProcessWorker:
    """A WorkerCore in its own Python process, talking over a socket pair (length-prefixed pickles).

    The child is a fresh interpreter (``python -c``) that imports only this module, never the
    parent's ``__main__`` (unlike multiprocessing's spawn), so any script or server that
    creates the app may start workers.  The child ends when the parent closes the socket or
    dies (EOF), and ignores SIGINT/SIGTERM so a signal to the whole process group leaves the
    shutdown to the server.  The parent side uses the event loop's socket API (no thread, no
    blocking while the worker computes).
    """

    def __init__(self) -> None:
        self._proc: subprocess.Popen[bytes] | None = None
        self._sock: socket.socket | None = None
        self._dead = False

    async def start(self) -> None:
        parent, child = socket.socketpair()
        fd = child.fileno()
        code = f"from exoassist.service.engine import worker_entry; worker_entry({fd})"
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=[fd], stdin=subprocess.DEVNULL,
                                          close_fds=True)
        finally:
            child.close()
        parent.setblocking(False)
        self._sock = parent
        await self.call([Cmd("ping")])

    def _died(self, exc: BaseException) -> WorkerDied:
        self._dead = True
        assert self._proc is not None
        try:
            self._proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        return WorkerDied(f"worker process {self._proc.pid} ended (exit code {self._proc.returncode}; "
                          f"{exc or type(exc).__name__})")

    async def _arecv_exact(self, n: int) -> bytes:
        assert self._sock is not None
        loop = asyncio.get_running_loop()
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            k = await loop.sock_recv_into(self._sock, view[got:])
            if k == 0:
                raise EOFError("the worker closed its socket")
            got += k
        return bytes(buf)

    async def call(self, cmds: list[Cmd]) -> list[Result]:
        if self._proc is None or self._sock is None:
            raise WorkerDied("worker process not started")
        if self._dead or self._proc.poll() is not None:
            self._dead = True
            raise WorkerDied(f"worker process {self._proc.pid} is not running (exit code {self._proc.returncode})")
        loop = asyncio.get_running_loop()
        try:
            await loop.sock_sendall(self._sock, _pack(cmds))
            (n,) = _HEADER.unpack(await self._arecv_exact(_HEADER.size))
            results: list[Result] = pickle.loads(await self._arecv_exact(n))
            return results
        except (EOFError, OSError) as exc:
            raise self._died(exc) from None
        except asyncio.CancelledError:
            self._dead = True  # a reply may still come: this socket is out of step now
            raise

    async def close(self) -> None:
        proc, sock = self._proc, self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setblocking(True)
                sock.settimeout(1.0)
                if not self._dead:
                    sock.sendall(_pack(None))
        if proc is not None:
            def stop() -> None:
                for action in (None, proc.terminate, proc.kill):
                    if action is not None:
                        with contextlib.suppress(OSError):
                            action()
                    try:
                        proc.wait(timeout=3.0)
                        return
                    except subprocess.TimeoutExpired:
                        continue

            await asyncio.get_running_loop().run_in_executor(None, stop)
        if sock is not None:
            sock.close()

    @property
    def pid(self) -> int:
        return self._proc.pid if self._proc is not None else 0


def worker_entry(fd: int) -> None:
    """Entry point of a worker process started by :class:`ProcessWorker` (``fd``: its socket)."""
    _worker_main(socket.socket(fileno=fd))


def make_worker(kind: Literal["process", "thread"]) -> Worker:
    return ProcessWorker() if kind == "process" else ThreadWorker()
