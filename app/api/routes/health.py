"""Liveness, readiness and map information."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from app.api.deps import RuntimeDep
from app.api.query_params import QueryCheckedRoute
from app.api.replies import HealthOut, MapInfoOut, ReadyOut, error_responses

router = APIRouter(tags=["health"], route_class=QueryCheckedRoute)


@router.get("/healthz", response_model=HealthOut)
async def healthz() -> HealthOut:
    """Liveness: the process is up."""
    return HealthOut(status="ok")


@router.get(
    "/readyz",
    response_model=ReadyOut,
    responses={503: {"model": ReadyOut, "description": "not ready (this body, not an error)"}},
)
async def readyz(request: Request) -> Any:
    """Readiness: the map and its error models are loaded and the session store answers."""
    runtime = getattr(request.app.state, "runtime", None)
    if runtime is not None:
        runtime.maybe_follow_current()  # report the version this replica would serve now
    served = runtime.locate if runtime is not None else None  # one snapshot: map + models
    models = served.models if served is not None else None
    sessions = getattr(request.app.state, "sessions", None)
    store_ok = sessions is not None and await run_in_threadpool(sessions.ping)
    ready = runtime is not None and models is not None and store_ok
    body = {
        "status": "ready" if ready else "not_ready",
        "map": runtime is not None,
        "map_version": served.map_version if served is not None else None,
        "error_models": models.version if models is not None else None,
        "session_store": "ok" if store_ok else "unavailable",
    }
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get("/v1/map", response_model=MapInfoOut, responses=error_responses(503))
async def map_info(runtime: RuntimeDep) -> Any:
    """The served map: traversals, conditions, feature preset, origin."""
    return runtime.map_info()


@router.get("/metrics", include_in_schema=False)
async def metrics(request: Request) -> Response:
    """Prometheus metrics."""
    sessions = getattr(request.app.state, "sessions", None)
    live = await run_in_threadpool(sessions.count) if sessions is not None else None
    runtime = getattr(request.app.state, "runtime", None)
    cache = runtime.locate.localizer.cache.stats() if runtime is not None else None
    probes = sessions.probe_failures if sessions is not None else 0
    return request.app.state.metrics.render(live, cache, probes)
