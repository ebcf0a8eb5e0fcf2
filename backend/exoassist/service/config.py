"""Service settings: limits, pacing and access, from defaults, the environment or the CLI.

Environment variables (all optional): ``EXOASSIST_TOKEN`` (control token; unset = anyone
may change), ``EXOASSIST_MAX_SESSIONS``, ``EXOASSIST_IDLE_TIMEOUT`` [s],
``EXOASSIST_WORKERS`` (stepping processes; 0 = a thread in the server process),
``EXOASSIST_ALLOWED_ORIGINS`` (comma-separated extra origins allowed to open websockets),
``EXOASSIST_MAX_CONN_PER_IP``, ``EXOASSIST_DATA`` (directory of the recorded runs).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

#: Largest HTTP body and websocket message accepted [bytes] (issue 4).
MAX_MESSAGE_BYTES = 64 * 1024


_ENV_OF = {"max_sessions": "EXOASSIST_MAX_SESSIONS", "idle_timeout": "EXOASSIST_IDLE_TIMEOUT",
           "workers": "EXOASSIST_WORKERS", "max_conn_per_ip": "EXOASSIST_MAX_CONN_PER_IP"}


class ConfigError(ValueError):
    """A bad service setting; the message names it."""


@dataclass(frozen=True)
class ServiceConfig:
    """How the service runs.

    token: the control token (None = open control); max_sessions: session limit including
    ``default``; idle_timeout [s]: a session with no watcher and no request for this long is
    removed (never ``default``); workers: stepping processes (0 = one thread in this process);
    tick [s]: stepping and batching period (a batch per tick, so 1/tick Hz >= 30 Hz);
    control_period [s]; backlog [s]: samples kept per run for late joiners; max_batch_rows:
    largest samples message; max_body / max_ws_message [bytes]; max_conn_per_ip: open
    websockets and in-flight HTTP requests per client address; ws_msg_rate [1/s]: client
    messages per second per socket; send_timeout [s]: a client that cannot take one message
    for this long is disconnected; allowed_origins: extra websocket origins besides the
    server's own; data_dir: where recorded runs go (None = not recorded); default_session:
    create ``default`` at start-up; warmup: build every controller once in each worker at
    start-up (so creating a session later does not stall the worker's other sessions);
    worker_timeout [s]: a worker that does not answer one tick's commands for this long (a hung
    solver) is stopped and started again, its sessions marked as failed.
    """

    token: str | None = None
    max_sessions: int = 64
    idle_timeout: float = 600.0
    workers: int = field(default_factory=lambda: max(1, min(os.cpu_count() or 1, 8)))
    tick: float = 0.025
    control_period: float = 0.005
    backlog: float = 60.0
    max_batch_rows: int = 2000
    max_body: int = MAX_MESSAGE_BYTES
    max_ws_message: int = MAX_MESSAGE_BYTES
    max_conn_per_ip: int = 128
    ws_msg_rate: float = 50.0
    send_timeout: float = 10.0
    allowed_origins: tuple[str, ...] = ()
    data_dir: Path | None = None
    default_session: bool = True
    warmup: bool = True
    worker_timeout: float = 30.0

    def __post_init__(self) -> None:
        if self.token is not None and (not self.token or len(self.token) > 1024 or not self.token.isprintable()):
            raise ConfigError("EXOASSIST_TOKEN: must be 1 to 1024 printable characters")
        ints = {"max_sessions": (1, 100_000), "workers": (0, 64), "max_batch_rows": (1, 1_000_000),
                "max_body": (1024, 1 << 30), "max_ws_message": (1024, 1 << 30), "max_conn_per_ip": (1, 1_000_000)}
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ConfigError(f"{name}: must be an integer in [{lo}, {hi}], got {v!r}")
        floats: dict[str, tuple[float, float]] = {
            "idle_timeout": (1.0, 1e7), "tick": (0.005, 1 / 30), "control_period": (1e-3, 0.1),
            "backlog": (1.0, 3600.0), "worker_timeout": (0.5, 3600.0), "ws_msg_rate": (0.1, 1e6),
            "send_timeout": (0.1, 3600.0)}
        for name, (flo, fhi) in floats.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not flo <= v <= fhi:
                raise ConfigError(f"{name}: must be a number in [{flo:g}, {fhi:g}], got {v!r}")

    @property
    def backlog_rows(self) -> int:
        """Samples kept per run (the late-joiner backlog)."""
        return math.ceil(self.backlog / self.control_period)

    def with_changes(self, **changes: object) -> ServiceConfig:
        return replace(self, **changes)  # type: ignore[arg-type]

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides: object) -> ServiceConfig:
        """Defaults, then the ``EXOASSIST_*`` environment, then ``overrides``."""
        env = os.environ if env is None else env
        kw: dict[str, object] = {}
        token = env.get("EXOASSIST_TOKEN")
        if token is not None and token != "":
            kw["token"] = token
        for var, name, conv in (
            ("EXOASSIST_MAX_SESSIONS", "max_sessions", int),
            ("EXOASSIST_IDLE_TIMEOUT", "idle_timeout", float),
            ("EXOASSIST_WORKERS", "workers", int),
            ("EXOASSIST_MAX_CONN_PER_IP", "max_conn_per_ip", int),
        ):
            raw = env.get(var)
            if raw:
                try:
                    kw[name] = conv(raw)
                except ValueError:
                    raise ConfigError(f"{var}: not a number: {raw!r}") from None
        origins = env.get("EXOASSIST_ALLOWED_ORIGINS")
        if origins:
            kw["allowed_origins"] = tuple(o.strip().rstrip("/") for o in origins.split(",") if o.strip())
        kw["data_dir"] = Path(env.get("EXOASSIST_DATA") or "data")
        kw.update(overrides)
        try:
            return cls(**kw)  # type: ignore[arg-type]
        except ConfigError as exc:  # name the variable the bad value came from
            field_name = str(exc).split(":", 1)[0]
            env_var = _ENV_OF.get(field_name)
            if env_var is not None and field_name not in overrides:
                raise ConfigError(f"{env_var}{str(exc)[len(field_name):]}") from None
            raise
