"""The FastAPI application: the HTTP API, the websocket stream, the page.

``create_app(config)`` builds it; the session manager, the run store and the stream hub
start in its lifespan and stop (every run's record flushed) when the server shuts down
(SIGTERM or Ctrl-C under uvicorn).  The OpenAPI page is at ``/docs``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Request, WebSocket
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..control import controller_names
from ..sim.columns import COLUMNS
from ..sim.csvio import rows_to_csv
from .auth import bearer, require_token
from .config import ServiceConfig
from .schema import (
    ControllerInfo,
    ErrorResponse,
    Health,
    SessionCreate,
    SessionCreated,
    SessionPatch,
    SessionState,
    wire_json_schema,
)
from .sessions import Conflict, LimitReached, SessionManager, SessionNotFound, SettingsError
from .spec import controller_fields
from .stream import Hub, session_stream

log = logging.getLogger(__name__)

FRONTEND_DIST = Path(__file__).resolve().parents[3] / "frontend" / "dist"

NO_FRONTEND = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>exoassist</title></head>
<body><h1>exoassist</h1><p>The service runs, but the dashboard page has not been built.</p>
<p>Build it with <code>cd frontend &amp;&amp; npm ci &amp;&amp; npm run build</code> (or <code>make run</code>),
then reload. The API is documented at <a href="/docs">/docs</a>.</p></body></html>"""

SessionId = Annotated[str, PathParam(min_length=1, max_length=200, description="session id ('default' always exists)")]


def _error(status: int, message: str, detail: Any = None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"message": message, "detail": detail if detail is not None else message})


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    text = {400: "malformed body (not UTF-8 JSON, or nested too deeply)", 401: "missing or wrong token", 404: "no such session", 409: "not possible in the session's state",
            413: "body too large", 422: "invalid input (the message names the field); nothing changed",
            429: "too many sessions or requests"}
    return {c: {"model": ErrorResponse, "description": text[c]} for c in codes}


def create_app(config: ServiceConfig | None = None, *, frontend_dir: Path | None = None,
               record: bool = True, store: Any = None) -> FastAPI:
    """The service.  ``record``: keep runs in the SQLite store under ``config.data_dir`` (opened
    at start-up), or in ``store`` (an open RunStore, closed at shutdown)."""
    config = config or ServiceConfig.from_env()
    given_store = store

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = given_store
        if store is None and record and config.data_dir is not None:
            from .store import RunStore

            store = RunStore(config.data_dir)
        app.state.store = store
        manager = SessionManager(config, recorder=store)
        app.state.manager = manager
        app.state.hub = Hub(config)
        try:
            await manager.start()
            yield
        finally:
            await app.state.hub.close_all()
            await manager.close()
            if store is not None:
                store.close()

    app = FastAPI(
        title="exoassist",
        version="0.1.0",
        summary="Live simulation of an assistive series-elastic exoskeleton under NMPC force control",
        description=("Sessions simulate the FUM-Physio arm with the FUM-LSEA actuator; samples stream over "
                     "`WS /ws/sessions/{id}` (see `GET /api/schema` for every message). With `EXOASSIST_TOKEN` "
                     "set, changes need `Authorization: Bearer <token>`."),
        lifespan=lifespan,
    )
    app.state.config = config
    from .limits import LimitsMiddleware

    app.add_middleware(LimitsMiddleware, config=config)
    _handlers(app)
    _routes(app)
    try:
        from . import runs_api

        app.include_router(runs_api.router)
    except ImportError:  # pragma: no cover - the recorded-runs API is optional
        log.warning("recorded runs API not available")
    dist = frontend_dir or FRONTEND_DIST
    if (dist / "index.html").is_file():
        app.mount("/", StaticFiles(directory=dist, html=True), name="page")
    else:
        @app.get("/", response_class=HTMLResponse, include_in_schema=False)
        async def no_page() -> str:
            return NO_FRONTEND
    return app


def _handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        items = []
        for e in exc.errors()[:20]:
            loc = [x if isinstance(x, int) else str(x) for x in e.get("loc", ())]
            items.append({"loc": loc, "msg": str(e.get("msg", "invalid")), "type": str(e.get("type", "value_error"))})
        first = items[0] if items else {"loc": [], "msg": "invalid input"}
        where = ".".join(str(x) for x in first["loc"] if x != "body") or "body"
        return _error(422, f"{where}: {first['msg']}", items)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 204:
            return Response(status_code=204)
        resp = _error(exc.status_code, str(exc.detail))
        for k, v in (exc.headers or {}).items():
            resp.headers[k] = v
        return resp

    @app.exception_handler(SettingsError)
    async def settings_error(request: Request, exc: SettingsError) -> JSONResponse:
        loc = ["body", *exc.field.split(".")]
        return _error(422, f"{exc.field}: {exc.message}", [{"loc": loc, "msg": exc.message, "type": "value_error"}])

    @app.exception_handler(SessionNotFound)
    async def not_found(request: Request, exc: SessionNotFound) -> JSONResponse:
        return _error(404, str(exc))

    @app.exception_handler(Conflict)
    async def conflict(request: Request, exc: Conflict) -> JSONResponse:
        return _error(409, str(exc))

    @app.exception_handler(LimitReached)
    async def limit(request: Request, exc: LimitReached) -> JSONResponse:
        return _error(429, str(exc))


def _manager(request: Request) -> SessionManager:
    m: SessionManager = request.app.state.manager
    return m


Manager = Annotated[SessionManager, Depends(_manager)]


def _routes(app: FastAPI) -> None:
    # The token is enforced by LimitsMiddleware for every change; the dependency documents it in
    # the OpenAPI page (only when this server has a token: otherwise no Authorization is needed).
    config: ServiceConfig = app.state.config
    Auth = [Depends(bearer), Depends(require_token)] if config.token is not None else []
    @app.get("/api/health", response_model=Health, response_model_exclude_none=True, tags=["service"])
    async def health(request: Request) -> Health:
        return Health(viser_port=getattr(request.app.state, "viser_port", None))

    @app.get("/api/stats", tags=["service"], summary="Engine counters: sessions, clients, worker load, loop lag")
    async def stats(request: Request, manager: Manager) -> dict[str, Any]:
        hub: Hub = request.app.state.hub
        return {**manager.stats(), "clients": len(hub.clients),
                "encode_cache": {"hits": hub.cache.hits, "misses": hub.cache.misses}}

    @app.get("/api/schema", tags=["service"], summary="JSON Schema of every wire model (HTTP bodies, websocket messages)")
    async def schema() -> dict[str, Any]:
        return wire_json_schema()

    @app.get("/api/controllers", response_model=list[ControllerInfo], tags=["service"],
             summary="The registered controllers and their settable parameters")
    async def controllers() -> list[ControllerInfo]:
        return [ControllerInfo.model_validate({"name": n, "fields": controller_fields(n)}) for n in controller_names()]

    @app.get("/api/sessions", response_model=list[SessionState], tags=["sessions"])
    async def list_sessions(manager: Manager) -> list[SessionState]:
        return manager.list()

    @app.post("/api/sessions", status_code=201, response_model=SessionCreated, tags=["sessions"],
              dependencies=Auth, responses=_errors(400, 401, 413, 422, 429))
    async def create_session(body: SessionCreate, manager: Manager) -> SessionCreated:
        return SessionCreated(id=await manager.create(body))

    @app.get("/api/sessions/{sid}", response_model=SessionState, tags=["sessions"], responses=_errors(404, 422))
    async def get_session(sid: SessionId, manager: Manager) -> SessionState:
        return manager.get(sid)

    @app.patch("/api/sessions/{sid}", response_model=SessionState, tags=["sessions"], dependencies=Auth,
               responses=_errors(400, 401, 404, 409, 413, 422),
               description=("Change any subset of the settings. alpha applies from the next sample; controller and "
                            "controller_params swap the controller (the run goes on); trajectory, omega and mismatch "
                            "start a new run; speed and paused only pace it."))
    async def patch_session(sid: SessionId, body: SessionPatch, manager: Manager) -> SessionState:
        return await manager.patch(sid, body)

    @app.delete("/api/sessions/{sid}", status_code=204, tags=["sessions"], dependencies=Auth,
                responses=_errors(400, 401, 404, 409, 413, 422), response_class=Response)
    async def delete_session(sid: SessionId, manager: Manager) -> Response:
        await manager.delete(sid)
        return Response(status_code=204)

    @app.post("/api/sessions/{sid}/reset", response_model=SessionState, tags=["sessions"], dependencies=Auth,
              responses=_errors(400, 401, 404, 409, 413, 422), summary="Start a new run at t = 0")
    async def reset_session(sid: SessionId, manager: Manager) -> SessionState:
        return await manager.reset(sid)

    @app.post("/api/sessions/{sid}/step", response_model=SessionState, tags=["sessions"], dependencies=Auth,
              responses=_errors(400, 401, 404, 409, 413, 422), summary="One control period of a paused session")
    async def step_session(sid: SessionId, manager: Manager) -> SessionState:
        return await manager.step(sid)

    @app.get("/api/sessions/{sid}/export.csv", tags=["sessions"], response_class=StreamingResponse,
             responses={**_errors(404, 422), 200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                                                    "description": "header " + ",".join(COLUMNS)}},
             summary="The current run's samples as CSV, with the columns of `exoassist simulate`")
    async def export_csv(sid: SessionId, request: Request, manager: Manager) -> StreamingResponse:
        run, _, rows = manager.samples(sid)
        store = request.app.state.store
        rid = manager.record_id(sid)
        name = f'attachment; filename="{sid}-run{run}.csv"'
        if store is not None and rid is not None:
            await run_in_threadpool(store.flush)
            pieces = store.iter_csv(rid)

            def body() -> Iterator[bytes]:
                for p in pieces:
                    yield p.encode("ascii")

            return StreamingResponse(body(), media_type="text/csv", headers={"Content-Disposition": name})
        text = rows_to_csv(rows)
        return StreamingResponse(iter([text.encode("ascii")]), media_type="text/csv",
                                 headers={"Content-Disposition": name})

    @app.websocket("/ws/sessions/{sid}")
    async def ws_session(ws: WebSocket, sid: str) -> None:
        await session_stream(ws, sid)
