"""Recorded runs: an embedded SQLite store that survives a crash.

Every session records its runs here: the settings at the start, each settings change
with its simulation time, every sample (one row of :data:`~exoassist.sim.columns.COLUMNS`
per control period) and the run's metrics.

Design
------
* One SQLite file (``$EXOASSIST_DATA/exoassist.sqlite3``, default ``./data``), WAL mode.
* The callers (the session engine on the event loop) never touch the disk: :meth:`RunStore.append`,
  :meth:`~RunStore.start_run`, :meth:`~RunStore.record_settings` and :meth:`~RunStore.finish`
  validate their input, copy it and put it on a queue.  One writer thread takes what has
  accumulated and commits it in **one transaction at least every ``flush_interval`` seconds**
  (default 0.25 s).  So after a ``kill -9`` at most the last ``flush_interval`` (plus one
  commit) of samples is lost.
* Samples are stored in **chunks**: one row per run per commit holding a float64 blob of
  shape (n, 13) and the index ``k0`` of its first sample.  30 sessions at 200 samples/s
  and 4 commits/s are 120 small inserts a second instead of 6000.  Measured with
  ``benchmarks/bench_store.py`` (2 cores, load ~4.8 from other work): 6000 samples/s in
  30 Hz batches cost the caller 10 us per ``append`` (median; p99 0.12 ms) and the writer
  1.3 % of its time (commits 3.5 ms mean with fsync); 111 bytes per sample on disk
  (80 MB per session-hour); a burst commits 1e6 samples/s; reads return 2.6e6 samples/s.
  One SQLite row per sample would also keep up (about 3e5 rows/s, 2.5 us CPU a row) but
  takes 146 bytes a sample and reads back 10x slower (2.5e5 samples/s).
* The metrics of a run (rms error, ISE, ...) are updated in the same transaction as its
  samples, so a run interrupted by a crash still lists metrics that match exactly the
  samples that survived.
* ``PRAGMA synchronous=FULL`` (the default here): every commit fsyncs the WAL, so a
  committed sample survives a power loss or kernel crash too, not only a crash of the
  process.  It is affordable because commits are few (4 a second) and happen in the writer
  thread, never on the event loop: measured on this machine's ext4 disk, a commit of 30 runs
  x 50 samples takes 1.8 ms median with FULL against 1.3 ms with NORMAL
  (``benchmarks/bench_store.py``).  ``synchronous="NORMAL"`` (no fsync per commit, the usual
  WAL choice) is durable against ``kill -9`` as well, since the WAL is already written to the
  OS; it can only lose the commits since the last checkpoint on a power loss, and the file
  stays consistent either way.  Pick it on a disk where fsync is slow.
* The writer holds an exclusive ``flock`` on ``<db>.lock`` (released by the kernel if the
  process dies), so two servers never record into the same file.  Opening the store for
  writing marks every run still ``running`` from a previous process as ``interrupted``.
* Reads open their own short-lived connection per call, so they run concurrently with
  the writer (WAL readers never block the writer nor wait for it).  A read first commits
  what is queued (a few ms at most; reads are for the API's thread pool, not the event
  loop), so it sees everything written before the call.

Time: ``started_at``/``ended_at``/``updated_at`` are Unix times [s]; ``t`` is simulation time [s].
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import queue
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..sim.columns import COLUMNS, INDEX
from ..sim.metrics import SATURATION_TOLERANCE

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Incremented whenever the tables change; stored as ``PRAGMA user_version``.
SCHEMA_VERSION = 1
DB_FILENAME = "exoassist.sqlite3"
DEFAULT_DATA_DIR = "data"
#: Longest time [s] between a call and the commit that makes it durable.
DEFAULT_FLUSH_INTERVAL = 0.25
#: Samples per stored chunk at most (a 4096 x 13 float64 blob is 426 KiB).
MAX_CHUNK_ROWS = 4096
NCOL = len(COLUMNS)
MAX_SESSION_LEN = 200
MAX_SETTINGS_BYTES = 64 * 1024
#: Samples queued but not yet committed at most (~100 MiB, about 3 min of 30 sessions when the
#: disk fails); beyond that a run's further samples are dropped (its record stays contiguous).
DEFAULT_MAX_BACKLOG_ROWS = 1_000_000

RunStatus = Literal["running", "finished", "stopped", "interrupted"]
#: running: open in the recording process; finished: ended by the engine (reset, delete);
#: stopped: open at a clean shutdown (SIGTERM); interrupted: the recording process died.
RUN_STATUSES: tuple[str, ...] = ("running", "finished", "stopped", "interrupted")

#: The metrics computed from the stored samples (the same definitions for every run).
STANDARD_METRICS: tuple[str, ...] = (
    "n_samples", "t_end", "rms_error", "max_abs_error", "ise", "max_abs_F_m", "rms_F_m", "saturated_fraction",
    "rms_tau_h", "rms_tau_req", "effort_saved",
)

_SCHEMA = f"""
CREATE TABLE runs (
    id          INTEGER PRIMARY KEY,
    session     TEXT    NOT NULL,
    status      TEXT    NOT NULL CHECK (status IN {RUN_STATUSES!r}),
    started_at  REAL    NOT NULL,
    ended_at    REAL,
    updated_at  REAL    NOT NULL,
    settings    TEXT    NOT NULL,
    metrics     TEXT    NOT NULL,
    n_samples   INTEGER NOT NULL DEFAULT 0,
    t_end       REAL
);
CREATE INDEX runs_by_session ON runs (session, id);
CREATE TABLE settings_changes (
    run_id      INTEGER NOT NULL REFERENCES runs (id),
    seq         INTEGER NOT NULL,
    t           REAL    NOT NULL,
    settings    TEXT    NOT NULL,
    PRIMARY KEY (run_id, seq)
) WITHOUT ROWID;
CREATE TABLE chunks (
    id          INTEGER PRIMARY KEY,
    run_id      INTEGER NOT NULL REFERENCES runs (id),
    k0          INTEGER NOT NULL,
    n           INTEGER NOT NULL,
    t0          REAL    NOT NULL,
    t1          REAL    NOT NULL,
    data        BLOB    NOT NULL,
    UNIQUE (run_id, k0)
);
"""


class StoreError(RuntimeError):
    """The store cannot do what was asked (closed, read-only, locked, or the disk failed)."""


class UnknownRunError(KeyError):
    """No run with this id."""

    def __init__(self, run_id: int) -> None:
        super().__init__(run_id)
        self.run_id = run_id

    def __str__(self) -> str:
        return f"no run with id {self.run_id}"


def default_db_path(path_or_dir: str | os.PathLike[str] | None = None) -> Path:
    """The database file for ``path_or_dir``: a ``*.sqlite3``/``*.sqlite``/``*.db`` file is used as
    given, anything else is a directory holding ``exoassist.sqlite3``.  ``None``: ``$EXOASSIST_DATA``
    or ``./data``."""
    if path_or_dir is None:
        path_or_dir = os.environ.get("EXOASSIST_DATA") or DEFAULT_DATA_DIR
    p = Path(path_or_dir)
    if p.suffix.lower() in (".sqlite3", ".sqlite", ".db") and not p.is_dir():
        return p
    return p / DB_FILENAME


def _json(value: Mapping[str, Any], what: str) -> str:
    if not isinstance(value, Mapping):
        raise ValueError(f"{what} must be a JSON object (a dict), got {type(value).__name__}")
    if not all(isinstance(k, str) for k in value):
        raise ValueError(f"{what}: every key must be a string")
    try:
        text = json.dumps(value, allow_nan=False, sort_keys=True, separators=(",", ":"))
    except ValueError as exc:
        raise ValueError(f"{what}: non-finite number ({exc})") from exc
    except (TypeError, RecursionError) as exc:
        raise ValueError(f"{what}: not JSON-serializable ({exc})") from exc
    if len(text) > MAX_SETTINGS_BYTES:
        raise ValueError(f"{what}: {len(text)} bytes of JSON, at most {MAX_SETTINGS_BYTES}")
    return text


def _finite_number(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number, got {type(value).__name__}")
    f = float(value)
    if not math.isfinite(f):
        raise ValueError(f"{what} must be finite, got {f}")
    return f


@dataclass
class _Accumulator:
    """Running sums over a run's samples, from which the standard metrics follow.

    The definitions are those of :mod:`exoassist.sim.metrics` (``exoassist reproduce``):
    ISE = sum e_k^2 T (Eq. 24, rectangle rule of the zero-order hold), T the control period
    if known, else the mean sample spacing; saturated_fraction needs the force limits.
    """

    control_period: float | None = None
    F_m_limits: tuple[float, float] | None = None
    n: int = 0
    t_first: float = 0.0
    t_last: float = 0.0
    sum_e2: float = 0.0
    max_abs_e: float = 0.0
    max_abs_F_m: float = 0.0
    sum_tau_h2: float = 0.0
    sum_tau_req2: float = 0.0
    sum_F_m2: float = 0.0
    n_saturated: int = 0

    def add(self, rows: FloatArray) -> None:
        if rows.shape[0] == 0:
            return
        with np.errstate(over="ignore", invalid="ignore"):  # absurd but finite samples: see metrics()
            self._add(rows)

    def _add(self, rows: FloatArray) -> None:
        e = rows[:, INDEX["error"]]
        if self.n == 0:
            self.t_first = float(rows[0, 0])
        self.n += rows.shape[0]
        self.t_last = float(rows[-1, 0])
        self.sum_e2 += float(np.dot(e, e))
        self.max_abs_e = max(self.max_abs_e, float(np.max(np.abs(e))))
        F_m = rows[:, INDEX["F_m"]]
        self.max_abs_F_m = max(self.max_abs_F_m, float(np.max(np.abs(F_m))))
        self.sum_F_m2 += float(np.dot(F_m, F_m))
        if self.F_m_limits is not None:
            lo, hi = self.F_m_limits
            tol = SATURATION_TOLERANCE * (hi - lo)
            self.n_saturated += int(np.count_nonzero((F_m <= lo + tol) | (F_m >= hi - tol)))
        th, tr = rows[:, INDEX["tau_h"]], rows[:, INDEX["tau_req"]]
        self.sum_tau_h2 += float(np.dot(th, th))
        self.sum_tau_req2 += float(np.dot(tr, tr))

    def metrics(self) -> dict[str, float | int]:
        """The standard metrics (:data:`STANDARD_METRICS`) [s, N, N^2 s, N m]; a metric that
        overflows (samples near 1e308) is left out rather than stored as infinity."""
        out: dict[str, float | int] = {"n_samples": self.n}
        if self.n == 0:
            return out
        T = self.control_period
        if T is None and self.n > 1:
            T = (self.t_last - self.t_first) / (self.n - 1)
        rms_h = math.sqrt(self.sum_tau_h2 / self.n)
        rms_req = math.sqrt(self.sum_tau_req2 / self.n)
        out.update(
            t_end=self.t_last,
            rms_error=math.sqrt(self.sum_e2 / self.n),
            max_abs_error=self.max_abs_e,
            max_abs_F_m=self.max_abs_F_m,
            rms_F_m=math.sqrt(self.sum_F_m2 / self.n),
            rms_tau_h=rms_h,
            rms_tau_req=rms_req,
        )
        if T is not None:
            out["ise"] = self.sum_e2 * T
        if self.F_m_limits is not None:
            out["saturated_fraction"] = self.n_saturated / self.n
        if rms_req > 0.0:
            out["effort_saved"] = 1.0 - rms_h / rms_req
        return {k: v for k, v in out.items() if math.isfinite(v)}


def compute_metrics(samples: ArrayLike, control_period: float | None = None,
                    F_m_limits: tuple[float, float] | None = None) -> dict[str, float | int]:
    """The standard metrics of an (n, 13) sample array, as the store records them."""
    acc = _Accumulator(control_period, F_m_limits)
    acc.add(np.asarray(samples, dtype=np.float64).reshape(-1, NCOL))
    return acc.metrics()


@dataclass
class _WriterRun:
    """What the writer thread knows about a run it records."""

    acc: _Accumulator = field(default_factory=_Accumulator)
    seq: int = 0  # settings changes written
    extra: dict[str, float | int] = field(default_factory=dict)


@dataclass
class _Barrier:
    event: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None
    stop: bool = False


@dataclass
class _OpenRun:
    """Caller-side state of a run that still accepts samples."""

    last_t: float = -math.inf
    last_settings_t: float = -math.inf
    dropped: int = 0  # rows refused because the backlog was full; the run ends where it stopped


class RunStore:
    """Recorded runs in one SQLite file; see the module docstring for the design.

    ``path_or_dir``: the database file or its directory (default ``$EXOASSIST_DATA`` or ``./data``).
    ``flush_interval`` [s]: the longest time between a call and its commit (0.01-1).
    ``synchronous``: ``"NORMAL"`` or ``"FULL"`` (see the module docstring).
    ``readonly``: open only for reading (no lock, no writer, no recovery; the file must exist).
    ``max_backlog_rows``: samples queued but not committed at most (while the disk fails);
    beyond it a run drops its further samples, counted as ``dropped_rows`` in its metrics.
    """

    def __init__(
        self,
        path_or_dir: str | os.PathLike[str] | None = None,
        *,
        flush_interval: float = DEFAULT_FLUSH_INTERVAL,
        synchronous: Literal["NORMAL", "FULL"] = "FULL",
        readonly: bool = False,
        max_backlog_rows: int = DEFAULT_MAX_BACKLOG_ROWS,
    ) -> None:
        fi = _finite_number(flush_interval, "flush_interval")
        if not 0.01 <= fi <= 1.0:
            raise ValueError(f"flush_interval must lie in [0.01, 1] s, got {fi}")
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous must be 'NORMAL' or 'FULL', got {synchronous!r}")
        self.path = default_db_path(path_or_dir)
        self.flush_interval = fi
        self.readonly = readonly
        if isinstance(max_backlog_rows, bool) or not isinstance(max_backlog_rows, int) or max_backlog_rows < 1:
            raise ValueError(f"max_backlog_rows must be a positive integer, got {max_backlog_rows!r}")
        self.max_backlog_rows = max_backlog_rows
        self._backlog = 0  # rows queued, not committed
        self._lock = threading.RLock()  # re-entrant: close() may run in a signal handler
        self._open: dict[int, _OpenRun] = {}
        self._closed = False
        self._queue: queue.SimpleQueue[tuple[Any, ...] | _Barrier] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._stats = {"commits": 0, "rows": 0, "chunks": 0, "commit_seconds": 0.0, "max_commit_seconds": 0.0,
                       "dropped_rows": 0}
        self._lock_fd: int | None = None
        self._conn: sqlite3.Connection | None = None
        self._thread: threading.Thread | None = None
        if readonly:
            if not self.path.is_file():
                raise StoreError(f"no run database at {self.path}")
            with self._reader() as conn:
                self._check_version(conn)
            self._closed = True  # nothing to write
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create the run directory {self.path.parent}: {exc}") from exc
        self._acquire_lock()
        try:
            self._conn = self._connect_writer(synchronous)
            try:
                self._next_id = self._recover()
            except sqlite3.DatabaseError as exc:
                raise StoreError(f"{self.path} is not a usable run database: {exc}") from exc
        except BaseException:
            if self._conn is not None:
                self._conn.close()
            self._release_lock()
            raise
        self._wruns: dict[int, _WriterRun] = {}
        self._thread = threading.Thread(target=self._writer, name=f"RunStore writer {self.path.name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ opening

    def _acquire_lock(self) -> None:
        try:
            fd = os.open(str(self.path) + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot create {self.path}.lock: {exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreError(f"{self.path} is being recorded by another exoassist process") from None
        self._lock_fd = fd

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def _connect_writer(self, synchronous: str) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None, check_same_thread=False)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open {self.path}: {exc}") from exc
        try:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(f"{self.path}: cannot switch to WAL mode (got {mode!r})")
            conn.execute(f"PRAGMA synchronous={synchronous}")
            conn.execute("PRAGMA journal_size_limit=67108864")
            conn.execute("PRAGMA foreign_keys=ON")
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version == 0:
                tables = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
                if tables:
                    raise StoreError(f"{self.path} is an SQLite database but not an exoassist run store")
                conn.executescript(f"BEGIN IMMEDIATE;{_SCHEMA}PRAGMA user_version={SCHEMA_VERSION};COMMIT;")
            else:
                self._check_version(conn)
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise StoreError(f"{self.path} is not a usable run database: {exc}") from exc
        except BaseException:
            conn.close()
            raise
        return conn

    def _check_version(self, conn: sqlite3.Connection) -> None:
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path} is not a usable run database: {exc}") from exc
        if version != SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} has schema version {version}; this exoassist reads version {SCHEMA_VERSION}")

    def _recover(self) -> int:
        """Mark the runs a dead process left open as interrupted; the next run id."""
        assert self._conn is not None
        with _transaction(self._conn):
            n = self._conn.execute("UPDATE runs SET status='interrupted' WHERE status='running'").rowcount
            last = self._conn.execute("SELECT COALESCE(MAX(id), 0) FROM runs").fetchone()[0]
        if n:
            log.warning("%s: %d run(s) of a previous process marked interrupted", self.path, n)
        return int(last) + 1

    # ------------------------------------------------------------------ writing (never blocks)

    def _check_writable(self) -> None:
        if self._closed:
            raise StoreError("the run store is read-only" if self.readonly else "the run store is closed")

    def start_run(self, session_id: str, settings: Mapping[str, Any], started_at: float | None = None, *,
                  control_period: float | None = None, F_m_limits: tuple[float, float] | None = None) -> int:
        """Begin a run of session ``session_id`` with ``settings`` (a JSON object); the new run id.

        ``started_at``: Unix time [s] (default now).  ``control_period`` [s] makes the ISE exact
        (default: the ``control_period`` in ``settings``, else the mean sample spacing);
        ``F_m_limits`` (F_m_min, F_m_max) [N] adds ``saturated_fraction`` to the metrics.
        """
        if not isinstance(session_id, str) or not 0 < len(session_id) <= MAX_SESSION_LEN:
            raise ValueError(f"session id must be a string of 1-{MAX_SESSION_LEN} characters")
        text = _json(settings, "settings")
        t0 = time.time() if started_at is None else _finite_number(started_at, "started_at")
        cp = settings.get("control_period")
        if control_period is None and isinstance(cp, (int, float)) and not isinstance(cp, bool):
            control_period = cp
        if control_period is not None:
            control_period = _finite_number(control_period, "control_period")
            if control_period <= 0:
                raise ValueError(f"control_period must be positive, got {control_period}")
        limits: tuple[float, float] | None = None
        if F_m_limits is not None:
            lo, hi = (_finite_number(v, "F_m_limits") for v in F_m_limits)
            if not lo < hi:
                raise ValueError(f"F_m_limits must satisfy F_m_min < F_m_max, got ({lo}, {hi})")
            limits = (lo, hi)
        with self._lock:
            self._check_writable()
            run_id = self._next_id
            self._next_id += 1
            self._open[run_id] = _OpenRun()
            self._queue.put(("start", run_id, session_id, t0, text, _Accumulator(control_period, limits)))
        return run_id

    def append(self, run_id: int, rows: ArrayLike) -> None:
        """Queue samples of ``run_id``: an (n, 13) array (or one row) in :data:`COLUMNS` order.

        Refused with ValueError, and nothing stored, if a value is non-finite, the shape is
        wrong, or t does not increase strictly (within the rows and after the stored ones).
        """
        a = np.array(rows, dtype=np.float64, copy=True)
        if a.ndim == 1 and a.size == NCOL:
            a = a.reshape(1, NCOL)
        if a.ndim != 2 or a.shape[1] != NCOL:
            raise ValueError(f"run {run_id}: rows must have shape (n, {NCOL}), got {a.shape}")
        if a.shape[0] == 0:
            return
        finite = np.isfinite(a)
        if not finite.all():
            r, c = np.argwhere(~finite)[0]
            raise ValueError(f"run {run_id}: row {r} has {COLUMNS[c]} = {a[r, c]}; nothing stored")
        t = a[:, 0]
        with self._lock:
            self._check_writable()
            st = self._open.get(run_id)
            if st is None:
                raise ValueError(f"run {run_id} is not open for recording")
            if t[0] <= st.last_t or (a.shape[0] > 1 and not np.all(np.diff(t) > 0)):
                raise ValueError(f"run {run_id}: t must increase strictly (last stored t = {st.last_t}, "
                                 f"got {t[0]}..{t[-1]}); nothing stored")
            n = a.shape[0]
            if st.dropped or self._backlog + n > self.max_backlog_rows:
                if not st.dropped:
                    log.error("%s: run %d stops recording at t = %s s: %d samples wait for the disk (%s)",
                              self.path, run_id, st.last_t, self._backlog, self._error)
                st.dropped += n
                self._stats["dropped_rows"] += n
                return
            st.last_t = float(t[-1])
            self._backlog += n
            self._queue.put(("rows", run_id, a))

    def record_settings(self, run_id: int, t: float, settings: Mapping[str, Any]) -> None:
        """Record a settings change (a JSON object, e.g. just the changed keys) applied from
        simulation time ``t`` [s] on."""
        tf = _finite_number(t, "t")
        text = _json(settings, "settings")
        with self._lock:
            self._check_writable()
            st = self._open.get(run_id)
            if st is None:
                raise ValueError(f"run {run_id} is not open for recording")
            st.last_settings_t = max(st.last_settings_t, tf)
            self._queue.put(("settings", run_id, tf, text))

    def finish(self, run_id: int, metrics: Mapping[str, Any] | None = None, *, ended_at: float | None = None,
               status: Literal["finished", "stopped"] = "finished") -> None:
        """End a run.  ``metrics``: extra finite numbers to keep with it (e.g. solver fallbacks);
        the standard metrics (:data:`STANDARD_METRICS`) are always computed from the stored
        samples, so a value given here under one of those names is replaced."""
        extra: dict[str, float | int] = {}
        for k, v in (metrics or {}).items():
            if not isinstance(k, str):
                raise ValueError("metrics: every key must be a string")
            f = _finite_number(v, f"metrics[{k!r}]")
            extra[k] = int(v) if isinstance(v, (int, np.integer)) else f
        t1 = time.time() if ended_at is None else _finite_number(ended_at, "ended_at")
        if status not in ("finished", "stopped"):
            raise ValueError(f"status must be 'finished' or 'stopped', got {status!r}")
        with self._lock:
            self._check_writable()
            st = self._open.pop(run_id, None)
            if st is None:
                raise ValueError(f"run {run_id} is not open for recording")
            if st.dropped:
                extra["dropped_rows"] = st.dropped
            self._queue.put(("finish", run_id, t1, status, extra))

    def is_open(self, run_id: int) -> bool:
        """Whether ``run_id`` still accepts samples in this process."""
        with self._lock:
            return run_id in self._open

    def _sync(self) -> None:
        """Before a read: commit what was queued so far (read your own writes).  If the disk
        fails, the read goes on with what is committed."""
        if self._closed or self._thread is None:
            return
        try:
            self.flush()
        except StoreError as exc:
            log.warning("%s: reading without the latest samples: %s", self.path, exc)

    def flush(self, timeout: float | None = 30.0) -> None:
        """Block until everything queued so far is committed (StoreError if the disk failed)."""
        if self._thread is None:
            return
        if not self._thread.is_alive():
            if self._error is not None:
                raise StoreError(f"the run store's writer stopped: {self._error}")
            return
        b = _Barrier()
        self._queue.put(b)
        if not b.event.wait(timeout):
            raise StoreError(f"the run store did not commit within {timeout} s")
        if b.error is not None:
            raise StoreError(f"recording to {self.path} failed: {b.error}") from b.error

    def close(self, timeout: float | None = 30.0) -> None:
        """Flush, end every open run as ``stopped``, stop the writer (idempotent).  Use on SIGTERM."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            now = time.time()
            for run_id, st in self._open.items():
                extra = {"dropped_rows": st.dropped} if st.dropped else {}
                self._queue.put(("finish", run_id, now, "stopped", extra))
            self._open.clear()
            b = _Barrier(stop=True)
            self._queue.put(b)
        assert self._thread is not None
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("%s: the writer did not stop within %s s", self.path, timeout)
            return
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._release_lock()
        if b.error is not None:
            raise StoreError(f"recording to {self.path} failed at close: {b.error}") from b.error

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> dict[str, Any]:
        """Writer counters: commits, rows, chunks, commit_seconds (total), max_commit_seconds, last_error."""
        return {**self._stats, "last_error": None if self._error is None else str(self._error)}

    # ------------------------------------------------------------------ the writer thread

    def _writer(self) -> None:
        pending: list[tuple[Any, ...]] = []
        deadline: float | None = None
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                op = self._queue.get(timeout=timeout)
            except queue.Empty:
                op = None
            if isinstance(op, _Barrier):
                op.error = self._commit(pending)
                if op.error is None:
                    pending, deadline = [], None
                if op.stop:
                    op.event.set()
                    return
                op.event.set()
                continue
            if op is not None:
                pending.append(op)
                if deadline is None:
                    deadline = time.monotonic() + self.flush_interval
            if deadline is not None and time.monotonic() >= deadline:
                if self._commit(pending) is None:
                    pending, deadline = [], None
                else:  # keep everything and retry after another interval
                    deadline = time.monotonic() + self.flush_interval

    def _commit(self, ops: list[tuple[Any, ...]]) -> BaseException | None:
        """Write ``ops`` in one transaction; the error, if any (then nothing is written)."""
        if not ops:
            return None
        assert self._conn is not None
        conn = self._conn
        t_start = time.perf_counter()
        changed: dict[int, _WriterRun] = {}
        buffers: dict[int, list[FloatArray]] = {}
        n_rows = n_chunks = 0

        def state(run_id: int) -> _WriterRun:
            s = changed.get(run_id)
            if s is None:
                old = self._wruns[run_id]
                s = changed[run_id] = replace(old, acc=replace(old.acc), extra=dict(old.extra))
            return s

        def write_rows(run_id: int) -> None:
            nonlocal n_rows, n_chunks
            parts = buffers.pop(run_id, None)
            if not parts:
                return
            s = state(run_id)
            rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
            for i in range(0, rows.shape[0], MAX_CHUNK_ROWS):
                c = rows[i:i + MAX_CHUNK_ROWS]
                conn.execute("INSERT INTO chunks (run_id, k0, n, t0, t1, data) VALUES (?, ?, ?, ?, ?, ?)",
                             (run_id, s.acc.n, c.shape[0], float(c[0, 0]), float(c[-1, 0]),
                              c.astype("<f8", copy=False).tobytes()))
                s.acc.add(c)
                n_chunks += 1
            n_rows += rows.shape[0]

        def update(run_id: int, s: _WriterRun, now: float) -> None:
            m = {**s.extra, **s.acc.metrics()}
            conn.execute("UPDATE runs SET metrics=?, n_samples=?, t_end=?, updated_at=? WHERE id=?",
                         (json.dumps(m, allow_nan=False), s.acc.n, s.acc.t_last if s.acc.n else None, now, run_id))

        try:
            with _transaction(conn):
                now = time.time()
                for op in ops:
                    kind = op[0]
                    if kind == "rows":
                        buffers.setdefault(op[1], []).append(op[2])
                    elif kind == "start":
                        _, run_id, session, t0, text, acc = op
                        conn.execute("INSERT INTO runs (id, session, status, started_at, updated_at, settings, "
                                     "metrics) VALUES (?, ?, 'running', ?, ?, ?, '{\"n_samples\":0}')",
                                     (run_id, session, t0, now, text))
                        changed[run_id] = _WriterRun(acc=replace(acc))
                    elif kind == "settings":
                        _, run_id, t, text = op
                        s = state(run_id)
                        conn.execute("INSERT INTO settings_changes (run_id, seq, t, settings) VALUES (?, ?, ?, ?)",
                                     (run_id, s.seq, t, text))
                        s.seq += 1
                    elif kind == "finish":
                        _, run_id, t1, status, extra = op
                        write_rows(run_id)
                        s = state(run_id)
                        s.extra.update({k: v for k, v in extra.items() if k not in STANDARD_METRICS})
                        update(run_id, s, now)
                        conn.execute("UPDATE runs SET status=?, ended_at=? WHERE id=?", (status, t1, run_id))
                for run_id in list(buffers):
                    write_rows(run_id)
                for run_id, s in changed.items():
                    update(run_id, s, now)
        except Exception as exc:  # sqlite3.Error, OSError (disk full, I/O error): keep the data, retry
            log.error("%s: commit of %d operations failed, will retry: %s", self.path, len(ops), exc)
            self._error = exc
            return exc
        self._error = None
        with self._lock:
            self._backlog -= n_rows
        for op in ops:
            if op[0] == "finish":
                changed.pop(op[1], None)
                self._wruns.pop(op[1], None)
        self._wruns.update(changed)
        dt = time.perf_counter() - t_start
        st = self._stats
        st["commits"] += 1
        st["rows"] += n_rows
        st["chunks"] += n_chunks
        st["commit_seconds"] += dt
        st["max_commit_seconds"] = max(st["max_commit_seconds"], dt)
        return None

    # ------------------------------------------------------------------ reading (any thread)

    def _reader(self) -> _ReadConnection:
        return _ReadConnection(self.path)

    def list_runs(self, session: str | None = None, limit: int | None = None, offset: int = 0) -> list[dict[str, Any]]:
        """Runs, newest first (optionally of one ``session``): dicts with id, session, status,
        started_at, ended_at, updated_at, settings, metrics, n_samples, t_end."""
        self._sync()
        sql = f"SELECT {_RUN_FIELDS} FROM runs"
        args: list[Any] = []
        if session is not None:
            sql += " WHERE session = ?"
            args.append(session)
        sql += " ORDER BY id DESC LIMIT ? OFFSET ?"
        args += [-1 if limit is None else int(limit), int(offset)]
        with self._reader() as conn:
            return [_run_dict(r) for r in conn.execute(sql, args)]

    def get_run(self, run_id: int) -> dict[str, Any]:
        """One run (as in :meth:`list_runs`) with its ``settings_history``; UnknownRunError if none."""
        run_id = _run_id(run_id)
        self._sync()
        with self._reader() as conn:
            row = conn.execute(f"SELECT {_RUN_FIELDS} FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise UnknownRunError(run_id)
            d = _run_dict(row)
            d["settings_history"] = _history(conn, run_id)
            return d

    def settings_history(self, run_id: int) -> list[dict[str, Any]]:
        """The settings changes of a run, in order: dicts ``{"t": s, "settings": {...}}``."""
        return list(self.get_run(run_id)["settings_history"])

    def samples(self, run_id: int) -> FloatArray:
        """Every stored sample of a run as an (n, 13) array in order."""
        parts = list(self._iter_chunks(run_id))
        if not parts:
            return np.empty((0, NCOL))
        return np.concatenate(parts) if len(parts) > 1 else parts[0].copy()

    def iter_csv(self, run_id: int, rows_per_piece: int = 2048, stride: int = 1) -> Iterator[str]:
        """The run as CSV text in pieces: header ``t,phi,...,tau_h`` then one line per sample
        (floats in shortest round-trip form, so the values read back exactly); with ``stride``
        > 1 only samples k = 0, stride, 2 stride, ... (for plotting long runs).
        UnknownRunError at the call, not at iteration."""
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        chunks = self._iter_chunks(run_id)

        def gen() -> Iterator[str]:
            yield ",".join(COLUMNS) + "\n"
            buf: list[str] = []
            k = 0  # index of the chunk's first sample
            for c in chunks:
                sel = c if stride == 1 else c[(-k) % stride::stride]
                k += c.shape[0]
                buf.extend(",".join(map(repr, r)) for r in sel.tolist())
                if len(buf) >= rows_per_piece:
                    yield "\n".join(buf) + "\n"
                    buf = []
            if buf:
                yield "\n".join(buf) + "\n"

        return gen()

    def _iter_chunks(self, run_id: int, page: int = 64) -> Iterator[FloatArray]:
        """The run's chunks in order, read a page at a time (short read transactions, so
        checkpoints are never held back by a slow download).  UnknownRunError at the call."""
        run_id = _run_id(run_id)
        self._sync()
        with self._reader() as conn:
            if conn.execute("SELECT 1 FROM runs WHERE id = ?", (run_id,)).fetchone() is None:
                raise UnknownRunError(run_id)

        def gen() -> Iterator[FloatArray]:
            k = 0
            while True:
                with self._reader() as conn:
                    rows = conn.execute("SELECT k0, n, data FROM chunks WHERE run_id = ? AND k0 >= ? "
                                        "ORDER BY k0 LIMIT ?", (run_id, k, page)).fetchall()
                if not rows:
                    return
                for k0, n, data in rows:
                    if k0 != k:
                        raise StoreError(f"run {run_id}: samples {k}..{k0 - 1} are missing from the store")
                    yield np.frombuffer(data, dtype="<f8").reshape(n, NCOL)
                    k = k0 + n

        return gen()


_RUN_FIELDS = "id, session, status, started_at, ended_at, updated_at, settings, metrics, n_samples, t_end"


def _run_dict(row: tuple[Any, ...]) -> dict[str, Any]:
    keys = [k.strip() for k in _RUN_FIELDS.split(",")]
    d = dict(zip(keys, row, strict=True))
    d["settings"] = json.loads(d["settings"])
    d["metrics"] = json.loads(d["metrics"])
    return d


def _history(conn: sqlite3.Connection, run_id: int) -> list[dict[str, Any]]:
    return [{"t": t, "settings": json.loads(s)} for t, s in
            conn.execute("SELECT t, settings FROM settings_changes WHERE run_id = ? ORDER BY seq", (run_id,))]


def _run_id(run_id: object) -> int:
    if isinstance(run_id, bool) or not isinstance(run_id, (int, np.integer)):
        raise UnknownRunError(run_id)  # type: ignore[arg-type]
    r = int(run_id)
    if not 1 <= r < 2**63:
        raise UnknownRunError(r)
    return r


class _transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on an exception) on an autocommit connection."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        elif self.conn.in_transaction:
            self.conn.execute("ROLLBACK")


class _ReadConnection:
    """A short-lived read-only connection (``query_only``), closed on exit."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.conn: sqlite3.Connection | None = None

    def __enter__(self) -> sqlite3.Connection:
        try:
            self.conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None)
            self.conn.execute("PRAGMA query_only=ON")
        except sqlite3.Error as exc:
            if self.conn is not None:
                self.conn.close()
            raise StoreError(f"cannot read {self.path}: {exc}") from exc
        return self.conn

    def __exit__(self, *exc: object) -> None:
        assert self.conn is not None
        self.conn.close()
