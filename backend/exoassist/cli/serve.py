"""``exoassist serve``: the live dashboard (API, websocket stream, page) and the viser 3D view."""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import logging
import os
import signal
from typing import Any

from . import common
from .main import CliError

DESCRIPTION = """\
Serve the live dashboard: the HTTP API (OpenAPI at /docs), the websocket stream
(/ws/sessions/{id}) and the plot page on --port, and the viser 3D view on --viser-port.
A shared session 'default' runs from the start.

Access: with EXOASSIST_TOKEN set, every change needs 'Authorization: Bearer <token>';
watching stays open.  Binding --host to anything but loopback needs EXOASSIST_TOKEN.

Environment: EXOASSIST_TOKEN, EXOASSIST_DATA (recorded runs, default ./data),
EXOASSIST_MAX_SESSIONS (64), EXOASSIST_IDLE_TIMEOUT (600 s), EXOASSIST_WORKERS (stepping
processes, default one per core), EXOASSIST_MAX_CONN_PER_IP (128),
EXOASSIST_ALLOWED_ORIGINS (extra page origins allowed to open websockets).

examples:
  exoassist serve
  EXOASSIST_TOKEN=secret exoassist serve --host 0.0.0.0 --port 8000 --viser-port 8080
"""


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number, got {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must lie in [1, 65535], got {v}")
    return v


def _workers(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= v <= 64:
        raise argparse.ArgumentTypeError(f"must lie in [0, 64], got {v}")
    return v


def register(subparsers: Any) -> None:
    p = common.add_command(subparsers, "serve", help="serve the live dashboard and the 3D view",
                           description=DESCRIPTION)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=_port, default=8000, help="HTTP port of the API and page (default 8000)")
    p.add_argument("--viser-port", type=_port, default=8080, help="port of the viser 3D view (default 8080)")
    p.add_argument("--no-viser", action="store_true", help="do not start the 3D view")
    p.add_argument("--no-record", action="store_true", help="do not record runs (EXOASSIST_DATA)")
    p.add_argument("--workers", type=_workers, default=None, metavar="N",
                   help="stepping processes (0 = a thread of the server; default one per core)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    p.set_defaults(func=main)


def check_host(host: str, token: str | None) -> None:
    """Refuse a non-loopback bind without a token (anyone on the network could change things)."""
    from ..service.auth import is_loopback

    if not is_loopback(host) and not token:
        raise CliError(f"--host {host}: refusing to listen beyond this machine without EXOASSIST_TOKEN "
                       "(anyone on the network could change the simulations); set EXOASSIST_TOKEN or use "
                       "--host 127.0.0.1")


def main(args: argparse.Namespace) -> int:
    from ..service.config import ConfigError, ServiceConfig

    token = os.environ.get("EXOASSIST_TOKEN") or None
    check_host(args.host, token)
    if args.port == args.viser_port and not args.no_viser:
        raise CliError(f"--viser-port {args.viser_port}: must differ from --port")
    overrides: dict[str, Any] = {}
    if args.workers is not None:
        overrides["workers"] = args.workers
    try:
        config = ServiceConfig.from_env(**overrides)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:  # uvloop (with uvicorn[standard]) makes the many small websocket writes cheaper
        import uvloop
    except ImportError:  # pragma: no cover
        return asyncio.run(_serve(args, config))
    return int(uvloop.run(_serve(args, config)))


async def _serve(args: argparse.Namespace, config: Any) -> int:
    import uvicorn

    from ..service.app import create_app

    store = None
    if not args.no_record and config.data_dir is not None:
        from ..service.store import RunStore, StoreError

        try:
            store = RunStore(config.data_dir)
        except (StoreError, OSError) as exc:
            raise CliError(f"EXOASSIST_DATA: cannot record runs: {exc} (choose another directory or --no-record)") from None
    app = create_app(config, record=not args.no_record, store=store)
    uconfig = uvicorn.Config(
        app, host=args.host, port=args.port, log_level=args.log_level, ws="websockets-sansio",
        ws_max_size=config.max_ws_message, ws_ping_interval=20.0, ws_ping_timeout=20.0,
        # per-message deflate would compress every batch once per client (no sharing of the
        # encoded batch): CPU the stepping needs; samples are ~50 KB/s per client uncompressed.
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=5, lifespan="on", h11_max_incomplete_event_size=config.max_body,
    )
    server = uvicorn.Server(uconfig)
    viewer_started = False

    async def start_viewer() -> None:
        nonlocal viewer_started
        while not server.started and not server.should_exit:
            await asyncio.sleep(0.05)
        if server.should_exit or args.no_viser:
            return
        if importlib.util.find_spec("exoassist.service.viewer3d") is None:
            logging.getLogger("exoassist").warning("3D view not available (exoassist.service.viewer3d missing)")
            return
        from ..service import viewer3d  # type: ignore[attr-defined]

        try:
            viewer3d.start_viewer(app.state.manager, args.viser_port, host=args.host, token=config.token)
            viewer_started = True
            app.state.viser_port = args.viser_port  # GET /api/health tells the page where the 3D view is
        except OSError as exc:
            logging.getLogger("exoassist").error("3D view not started on port %d: %s", args.viser_port, exc)

    task = asyncio.create_task(start_viewer())
    # uvicorn handles SIGTERM/SIGINT (graceful shutdown: streams closed, runs flushed) and then
    # re-raises the signal with the handler found before it: make that one harmless, so a clean
    # shutdown exits 0.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: setattr(server, "should_exit", True))
    try:
        await server.serve()
    finally:
        task.cancel()
        if viewer_started:
            from ..service import viewer3d as v3d  # type: ignore[attr-defined]

            v3d.stop_viewer()
    return 0 if server.started else 1
