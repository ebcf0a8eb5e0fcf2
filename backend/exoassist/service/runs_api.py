"""HTTP API of the recorded runs: list, one run with its settings history, CSV export.

Wiring (the app owns the store)::

    from exoassist.service.store import RunStore
    from exoassist.service import runs_api

    app.state.store = RunStore()          # at start-up (lifespan); store.close() at shutdown
    app.include_router(runs_api.router)

The routes read the store through the dependency :func:`get_store`, which returns
``request.app.state.store``; tests may use ``app.dependency_overrides[runs_api.get_store]``.
The handlers are plain ``def`` so FastAPI runs them in its thread pool: SQLite reads never
block the event loop.  A read first commits what the sessions have queued, so it shows every
sample recorded before the request.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel

# The response models live with the rest of the wire schema (and so reach wire.ts).
from .schema import RunDetail, RunSummary, SettingsChange
from .store import RunStore, StoreError, UnknownRunError

router = APIRouter(prefix="/api/runs", tags=["runs"])

#: Largest run id accepted (SQLite's INTEGER); larger or < 1 -> 422.
MAX_RUN_ID = 2**63 - 1

__all__ = ["RunDetail", "RunSummary", "SettingsChange", "get_store", "router"]


class ErrorBody(BaseModel):
    detail: str


def get_store(request: Request) -> RunStore:
    """The app's run store (``app.state.store``); 503 if recording is not set up."""
    store = getattr(request.app.state, "store", None)
    if not isinstance(store, RunStore):
        raise HTTPException(status_code=503, detail="run recording is not enabled on this server")
    return store


StoreDep = Annotated[RunStore, Depends(get_store)]
RunId = Annotated[int, Path(ge=1, le=MAX_RUN_ID, description="run id")]
_404: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody, "description": "no run with this id"}}


def _unavailable(exc: StoreError) -> HTTPException:
    return HTTPException(status_code=503, detail=f"the run store is unavailable: {exc}")


@router.get("", response_model=list[RunSummary], summary="List recorded runs, newest first")
def list_runs(
    store: StoreDep,
    session: Annotated[str | None, Query(min_length=1, max_length=200, description="only this session's")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> list[dict[str, Any]]:
    try:
        return store.list_runs(session=session, limit=limit, offset=offset)
    except StoreError as exc:
        raise _unavailable(exc) from exc


@router.get("/{run_id}", response_model=RunDetail, responses=_404, summary="One run with its settings history")
def get_run(run_id: RunId, store: StoreDep) -> dict[str, Any]:
    try:
        return store.get_run(run_id)
    except UnknownRunError as exc:
        raise HTTPException(status_code=404, detail=str(exc)) from exc
    except StoreError as exc:
        raise _unavailable(exc) from exc


@router.get(
    "/{run_id}/export.csv",
    response_class=StreamingResponse,
    responses={**_404, 200: {"content": {"text/csv": {}}, "description": "header t,phi,...,tau_h; one line a sample"}},
    summary="The run's samples as CSV, with the columns of `exoassist simulate`",
)
def export_csv(
    run_id: RunId,
    store: StoreDep,
    stride: Annotated[int, Query(ge=1, le=100_000, description="every stride-th sample only (1: all)")] = 1,
) -> StreamingResponse:
    try:
        pieces = store.iter_csv(run_id, stride=stride)
    except UnknownRunError as exc:
        raise HTTPException(status_code=404, detail=str(exc)) from exc
    except StoreError as exc:
        raise _unavailable(exc) from exc

    def body() -> Iterator[bytes]:
        for p in pieces:
            yield p.encode("ascii")

    return StreamingResponse(body(), media_type="text/csv",
                             headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'})
