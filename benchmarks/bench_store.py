"""Benchmark of the run store (exoassist.service.store): not a test, numbers to read.

    .venv/bin/python benchmarks/bench_store.py [--sessions 30] [--rate 200] [--duration 10] [--batch 7]

1. live load: ``--sessions`` runs each appending ``--rate`` samples/s at wall-clock pace in
   batches of ``--batch`` rows (the session engine's 30 Hz stream batches), for ``--duration`` s.
   Reports the caller's cost per append (what the event loop pays), the whole process's CPU
   share, commits/s, the longest commit and the bytes stored per sample.
2. burst: as many rows as possible, then flush: the writer's ceiling in rows/s.
3. the alternative design, one SQLite row per sample (13 REAL columns), for comparison.
4. synchronous=NORMAL vs FULL: the time of one commit (the writer thread's, never the loop's).

The machine is shared: check ``uptime`` and rerun when the load is low.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from exoassist.service.store import RunStore
from exoassist.sim.columns import COLUMNS

NCOL = len(COLUMNS)


def _rows(k0: int, n: int, T: float, rng: np.random.Generator) -> np.ndarray:
    a = rng.standard_normal((n, NCOL))
    a[:, 0] = (k0 + np.arange(n)) * T
    return a


def live(sessions: int, rate: float, duration: float, batch: int, synchronous: str) -> None:
    rng = np.random.default_rng(0)
    T = 1.0 / rate
    with tempfile.TemporaryDirectory() as d:
        store = RunStore(d, synchronous=synchronous)  # type: ignore[arg-type]
        runs = [store.start_run(f"s{i}", {"controller": "nmpc", "alpha": 0.5}) for i in range(sessions)]
        k = [0] * sessions
        costs: list[float] = []
        cpu0, wall0 = time.process_time(), time.perf_counter()
        # the rows are made up front of each tick so that only append() is timed
        period = batch / rate
        next_tick = wall0
        while time.perf_counter() - wall0 < duration:
            for i, r in enumerate(runs):
                rows = _rows(k[i], batch, T, rng)
                t0 = time.perf_counter()
                store.append(r, rows)
                costs.append(time.perf_counter() - t0)
                k[i] += batch
            next_tick += period
            time.sleep(max(0.0, next_tick - time.perf_counter()))
        store.flush()
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        st = store.stats()
        store.close()
        size = sum(f.stat().st_size for f in Path(d).iterdir())
    n = sum(k)
    costs.sort()
    print(f"live load, synchronous={synchronous}: {sessions} sessions x {rate:g} samples/s in batches of {batch}, "
          f"{wall:.1f} s")
    print(f"  rows {n} = {n / wall:.0f} rows/s; appends {len(costs)} = {len(costs) / wall:.0f}/s")
    print(f"  append() per call: median {statistics.median(costs) * 1e6:.1f} us, "
          f"p99 {costs[int(0.99 * (len(costs) - 1))] * 1e6:.1f} us, max {costs[-1] * 1e6:.0f} us")
    print(f"  process CPU {cpu / wall * 100:.1f} % of one core (includes making the random rows)")
    print(f"  writer: {st['commits'] / wall:.1f} commits/s, {st['chunks'] / wall:.0f} chunks/s, "
          f"commit mean {st['commit_seconds'] / max(st['commits'], 1) * 1e3:.2f} ms, "
          f"max {st['max_commit_seconds'] * 1e3:.1f} ms, busy {st['commit_seconds'] / wall * 100:.1f} %")
    print(f"  disk {size / n:.0f} bytes/sample -> {size / n * rate * 3600 / 1e6:.0f} MB per session-hour")


def burst(n_rows: int, batch: int) -> None:
    rng = np.random.default_rng(1)
    data = _rows(0, n_rows, 0.005, rng)
    with tempfile.TemporaryDirectory() as d:
        store = RunStore(d)
        r = store.start_run("burst", {})
        t0 = time.perf_counter()
        for i in range(0, n_rows, batch):
            store.append(r, data[i:i + batch])
        t_q = time.perf_counter() - t0
        store.flush()
        t_all = time.perf_counter() - t0
        t_r = time.perf_counter()
        back = store.samples(r)
        t_read = time.perf_counter() - t_r
        t_c = time.perf_counter()
        n_csv = sum(len(p) for p in store.iter_csv(r))
        t_csv = time.perf_counter() - t_c
        store.close()
    assert np.array_equal(back, data)
    print(f"burst: {n_rows} rows in batches of {batch}: queued in {t_q:.2f} s, committed after {t_all:.2f} s "
          f"= {n_rows / t_all:.0f} rows/s; read back {n_rows / t_read:.0f} rows/s; "
          f"CSV {n_rows / t_csv:.0f} rows/s ({n_csv / t_csv / 1e6:.1f} MB/s)")


def row_per_sample(n_rows: int, per_commit: int) -> None:
    rng = np.random.default_rng(2)
    data = _rows(0, n_rows, 0.005, rng)
    with tempfile.TemporaryDirectory() as d:
        conn = sqlite3.connect(os.path.join(d, "x.sqlite3"), isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        cols = ", ".join(f'"{c}" REAL' for c in COLUMNS)
        conn.execute(f"CREATE TABLE s (run_id INTEGER, k INTEGER, {cols}, PRIMARY KEY (run_id, k))")
        q = f"INSERT INTO s VALUES (?, ?, {', '.join('?' * NCOL)})"
        cpu0, t0 = time.process_time(), time.perf_counter()
        for i in range(0, n_rows, per_commit):
            conn.execute("BEGIN")
            conn.executemany(q, ((1, i + j, *r) for j, r in enumerate(data[i:i + per_commit].tolist())))
            conn.execute("COMMIT")
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        names = ", ".join(f'"{c}"' for c in COLUMNS)
        t_r = time.perf_counter()
        back = np.array(conn.execute(f"SELECT {names} FROM s WHERE run_id = 1 ORDER BY k").fetchall())
        t_read = time.perf_counter() - t_r
        assert np.array_equal(back, data)
        conn.close()
        size = sum(f.stat().st_size for f in Path(d).iterdir())
    print(f"alternative, one row per sample: {n_rows / wall:.0f} rows/s ({per_commit} per commit), "
          f"CPU {cpu / n_rows * 1e6:.1f} us/row -> {cpu / n_rows * 6000 * 100:.0f} % of a core at 6000 rows/s, "
          f"{size / n_rows:.0f} bytes/sample; read back {n_rows / t_read:.0f} rows/s")


def commit_latency(synchronous: str, n: int = 40) -> None:
    rng = np.random.default_rng(3)
    with tempfile.TemporaryDirectory(dir=".") as d:  # on the disk the service uses, not a tmpfs
        store = RunStore(d, synchronous=synchronous)  # type: ignore[arg-type]
        runs = [store.start_run(f"s{i}", {}) for i in range(30)]
        times = []
        for j in range(n):
            for r in runs:
                store.append(r, _rows(50 * j, 50, 0.005, rng))
            t0 = time.perf_counter()
            store.flush()
            times.append(time.perf_counter() - t0)
        store.close()
    times.sort()
    print(f"commit of 30 x 50 rows, synchronous={synchronous}: median {statistics.median(times) * 1e3:.2f} ms, "
          f"max {times[-1] * 1e3:.1f} ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=30)
    ap.add_argument("--rate", type=float, default=200.0, help="samples/s per session")
    ap.add_argument("--duration", type=float, default=10.0, help="s of live load")
    ap.add_argument("--batch", type=int, default=7, help="rows per append() in the live load")
    ap.add_argument("--burst-rows", type=int, default=600_000)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; sqlite {sqlite3.sqlite_version}")
    live(args.sessions, args.rate, args.duration, args.batch, "FULL")
    live(args.sessions, args.rate, args.duration / 2, 1, "FULL")
    burst(args.burst_rows, 100)
    row_per_sample(min(args.burst_rows, 120_000), 1500)
    commit_latency("NORMAL")
    commit_latency("FULL")
    return 0


if __name__ == "__main__":
    sys.exit(main())
