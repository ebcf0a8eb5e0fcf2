"""Scale benchmark of the live service (issue 3): not a test, numbers to read.

    .venv/bin/python benchmarks/bench_scale.py [--sessions 30] [--viewers 60] [--controller nmpc]
        [--duration 30] [--workers N] [--no-record] [--json FILE]

Starts ``exoassist serve`` as its own process (API + stream; no viser), creates ``--sessions``
sessions running ``--controller`` (trajectories I, II, III in turn), opens one websocket client
per session plus ``--viewers`` clients of ``default``, and for ``--duration`` seconds records,
for every client, the arrival time of each samples message, its ``run``/``k0`` and its row count.

Reported per client and overall:
* pace: simulated seconds received / wall seconds (the issue's target: >= 0.95 for everyone);
* gaps between consecutive batches: p50, p99, max (target: p99 < 100 ms for every client);
* contiguity: every batch starts where the previous one ended (no gap, no repeat);
* memory: resident memory of the server and its worker processes before and after creating
  the sessions, per session.
* CPU: the server's and the workers' CPU seconds over the measurement, as a share of the wall
  time (2 cores = 200 %).

The clients run in this process and parse only the message head and the row count (no full
JSON decode), so they take little CPU; they still share the machine with the server.  The
machine may be shared with other work: ``uptime`` is printed; rerun when the load is low.

Measured 2026-12-14 on the 2-core development machine, default settings (2 worker processes,
recording on, NMPC, 25 ms ticks), 30 sessions + 60 viewers for 70 s, load average 0.3 before:
pace 1.000 for every client, p99 gap 32 ms (worst client), longest single gap 107 ms, no gap or
repeat in any stream; CPU: server 23 %, workers 22 % + 21 %, these clients 13 %; memory
1.75 MiB per session (resident memory of server + workers, 60 s ring full).  With other work
on the machine (load average ~3): pace >= 0.99, p99 gaps 55-100 ms, the stalls being the OS
running other processes (the workers' CPU time per call stayed <= 20 ms).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

T = 0.005
HEAD = re.compile(r'^\{"type":"samples","run":(\d+),"k0":(\d+),"data":\{"t":\[')


@dataclass
class ClientLog:
    session: str
    arrivals: list[float] = field(default_factory=list)
    first_k: int | None = None
    k: int | None = None
    run: int | None = None
    rows: int = 0
    breaks: int = 0  # gaps or repeats in k
    closed: str | None = None
    t_first: float = 0.0
    t_last: float = 0.0


def _rows_in(text: str, start: int) -> int:
    end = text.index("]", start)
    return 0 if end == start else text.count(",", start, end) + 1


async def watch(url: str, log: ClientLog, stop: asyncio.Event, measure_from: float) -> None:
    try:
        async with websockets.connect(url, max_size=None, open_timeout=60) as ws:
            while not stop.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), 1.0)
                except TimeoutError:
                    continue
                assert isinstance(text, str)
                m = HEAD.match(text)
                if m is None:
                    continue  # state / error messages
                now = time.monotonic()
                run, k0 = int(m.group(1)), int(m.group(2))
                n = _rows_in(text, m.end())
                if log.run is not None and run == log.run and k0 != log.k:
                    log.breaks += 1
                log.run, log.k = run, k0 + n
                if now >= measure_from:
                    if log.first_k is None:
                        log.first_k, log.t_first = k0, now
                    log.arrivals.append(now)
                    log.rows += n
                    log.t_last = now
    except websockets.ConnectionClosed as exc:
        log.closed = f"{exc.rcvd.code if exc.rcvd else '?'} {exc.rcvd.reason if exc.rcvd else ''}"


def _rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


async def bench(args: argparse.Namespace) -> dict[str, Any]:
    port = _free_port()
    data = tempfile.mkdtemp(prefix="exoassist-bench-")
    env = {**os.environ, "EXOASSIST_DATA": data, "EXOASSIST_MAX_SESSIONS": str(max(64, args.sessions + 1)),
           "EXOASSIST_MAX_CONN_PER_IP": str(args.sessions + args.viewers + 20)}
    env.pop("EXOASSIST_TOKEN", None)
    cmd = [str(Path(sys.executable).with_name("exoassist")), "serve", "--port", str(port), "--no-viser",
           "--log-level", "warning"]
    if args.workers is not None:
        cmd += ["--workers", str(args.workers)]
    if args.no_record:
        cmd.append("--no-record")
    server = subprocess.Popen(cmd, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=60) as h:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if (await h.get("/api/health")).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if server.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("the server did not start")
                await asyncio.sleep(0.2)
            await asyncio.sleep(1.0)
            workers = _children(server.pid)
            pids = [server.pid, *workers]
            rss0 = sum(_rss_kib(p) for p in pids)
            ids = []
            for i in range(args.sessions):
                r = await h.post("/api/sessions", json={"controller": args.controller,
                                                        "trajectory": ("I", "II", "III")[i % 3], "alpha": 0.5})
                r.raise_for_status()
                ids.append(r.json()["id"])
            await asyncio.sleep(1.0)
            rss1 = sum(_rss_kib(p) for p in pids)

            stop = asyncio.Event()
            measure_from = time.monotonic() + args.warmup
            logs = [ClientLog(sid) for sid in ids] + [ClientLog("default") for _ in range(args.viewers)]
            tasks = [asyncio.create_task(watch(f"ws://127.0.0.1:{port}/ws/sessions/{lg.session}", lg, stop,
                                               measure_from)) for lg in logs]
            await asyncio.sleep(max(0.0, measure_from - time.monotonic()))
            cpu0 = {p: _cpu_s(p) for p in pids}
            me0 = _cpu_s(os.getpid())
            states0 = {s["id"]: s["t"] for s in (await h.get("/api/sessions")).json()}
            w0 = time.monotonic()
            await asyncio.sleep(args.duration)
            wall = time.monotonic() - w0
            states1 = {s["id"]: s for s in (await h.get("/api/sessions")).json()}
            cpu1 = {p: _cpu_s(p) for p in pids}
            me1 = _cpu_s(os.getpid())
            server_stats = (await h.get("/api/stats")).json()
            rss2 = sum(_rss_kib(p) for p in pids)
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()

    per_client = []
    for lg in logs:
        arr = np.asarray(lg.arrivals)
        gaps = np.diff(arr) if arr.size > 1 else np.array([])
        span = lg.t_last - lg.t_first
        pace = (lg.rows * T) / span if span > 0 else 0.0
        per_client.append({"session": lg.session, "pace": pace, "batches": int(arr.size),
                           "gap_p50_ms": 1e3 * _pct(gaps, 50), "gap_p99_ms": 1e3 * _pct(gaps, 99),
                           "gap_max_ms": 1e3 * (float(gaps.max()) if gaps.size else float("nan")),
                           "breaks": lg.breaks, "closed": lg.closed})
    sess_pace = [(states1[s]["t"] - states0[s]) / wall for s in ids if s in states1 and s in states0]
    cpu = {("server" if p == pids[0] else f"worker {p}"): 100 * (cpu1[p] - cpu0[p]) / wall for p in pids}
    paces = np.array([c["pace"] for c in per_client])
    p99s = np.array([c["gap_p99_ms"] for c in per_client])
    return {
        "load_average": os.getloadavg(), "cores": os.cpu_count(), "controller": args.controller,
        "sessions": args.sessions, "viewers": args.viewers, "duration_s": wall, "workers": len(workers),
        "recording": not args.no_record,
        "client_pace_min": float(paces.min()), "client_pace_median": float(np.median(paces)),
        "clients_below_0.95": int((paces < 0.95).sum()),
        "gap_p99_ms_max_over_clients": float(np.nanmax(p99s)), "gap_p99_ms_median": float(np.nanmedian(p99s)),
        "gap_max_ms_over_clients": float(np.nanmax([c["gap_max_ms"] for c in per_client])),
        "clients_p99_over_100ms": int((p99s >= 100).sum()),
        "breaks_total": int(sum(c["breaks"] for c in per_client)),
        "closed_clients": [c["closed"] for c in per_client if c["closed"]],
        "session_pace_min": min(sess_pace) if sess_pace else None,
        "session_status": sorted({states1[s]["status"] for s in ids if s in states1}),
        "cpu_percent": cpu, "bench_clients_cpu_percent": 100 * (me1 - me0) / wall,
        "server_loop_lag_ms": server_stats.get("loop_lag_ms"), "server_workers": server_stats.get("workers"),
        "rss_mib": {"before_sessions": rss0 / 1024, "with_sessions": rss1 / 1024, "after_run": rss2 / 1024},
        "rss_per_session_mib": (rss2 - rss0) / 1024 / max(1, args.sessions),
        "per_client": per_client,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=30)
    ap.add_argument("--viewers", type=int, default=60)
    ap.add_argument("--controller", default="nmpc")
    ap.add_argument("--duration", type=float, default=30.0, help="measured seconds")
    ap.add_argument("--warmup", type=float, default=5.0, help="seconds after connecting before measuring")
    ap.add_argument("--workers", type=int, default=None, help="server stepping processes (default: one per core)")
    ap.add_argument("--no-record", action="store_true", help="run the server without recording runs")
    ap.add_argument("--json", type=Path, default=None, help="also write the full result here")
    args = ap.parse_args()
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    res = asyncio.run(bench(args))
    summary = {k: v for k, v in res.items() if k != "per_client"}
    print(json.dumps(summary, indent=2, default=float))
    ok = res["clients_below_0.95"] == 0 and res["clients_p99_over_100ms"] == 0 and res["breaks_total"] == 0 \
        and not res["closed_clients"]
    print("TARGET MET" if ok else "TARGET NOT MET", "(pace >= 0.95 and p99 gap < 100 ms for every client, "
          "no gaps or repeats)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
