"""Operator endpoints: background jobs (rebuild, add or retire a traversal), versions."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Request, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from app.api.auth import AdminDep
from app.api.deps import RuntimeDep, SettingsDep
from app.api.errors import ApiError
from app.api.query_params import QueryCheckedRoute
from app.api.replies import (
    JobAccepted,
    JobList,
    JobOut,
    MapVersionList,
    MapVersionOut,
    VersionsOut,
    error_responses,
)
from app.api.schemas import TRAVERSAL_NAME, TraversalAddIn
from app.services.rebuild import JobBusy
from app.services.runtime import MapRuntime
from app.storage.jobs import JobStoreUnavailable
from app.storage.map_versions import list_map_versions

router = APIRouter(prefix="/v1/admin", tags=["admin"], route_class=QueryCheckedRoute)

AUTH = (401, 403)


def _start(request: Request, runtime: MapRuntime, kind: str, params: dict[str, Any]) -> JobAccepted:
    if runtime.store.is_locked():  # a build started outside the service, over the shared volume
        raise ApiError(409, "rebuild_in_progress",
                       "another process (replica or CLI) is changing this map's models")  # fmt: skip
    try:
        job = request.app.state.jobs.start(kind, params)
    except JobBusy as busy:
        raise ApiError(409, "rebuild_in_progress", str(busy), busy.job) from None
    except JobStoreUnavailable as exc:
        raise ApiError(503, "job_store_unavailable", str(exc)) from None
    return JobAccepted(
        job_id=job.id, kind=kind, state=job.state, status_url=f"/v1/admin/jobs/{job.id}"
    )


@router.post(
    "/error-models/rebuild",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobAccepted,
    responses=error_responses(*AUTH, 409, 503),
)
async def rebuild(request: Request, _: AdminDep, runtime: RuntimeDep) -> JobAccepted:
    """Start an error-model rebuild (cross-validation + fit) outside the request path."""
    return await run_in_threadpool(_start, request, runtime, "error-models", {})


@router.post(
    "/traversals",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobAccepted,
    responses=error_responses(*AUTH, 409, 422, 503),
)
async def add_traversal(
    body: TraversalAddIn, request: Request, _: AdminDep, runtime: RuntimeDep, settings: SettingsDep
) -> JobAccepted:
    """Add a traversal (a folder under CREDLOC_IMPORT_ROOT): extract it, match its new pairs,
    refit, publish a new map version."""
    src = _import_source(settings.import_root, body.src)
    name = body.name or src.name
    if name in runtime.bundle.traversal_names():
        raise ApiError(409, "traversal_exists", f"the map already has a traversal named {name!r}")
    return await run_in_threadpool(_start, request, runtime, "add-traversal",
                                   {"src": str(src), "name": name})  # fmt: skip


@router.delete(
    "/traversals/{name}",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobAccepted,
    responses=error_responses(*AUTH, 404, 409, 503),
)
async def retire_traversal(
    name: Annotated[str, PathParam(pattern=TRAVERSAL_NAME)],
    request: Request, _: AdminDep, runtime: RuntimeDep,
) -> JobAccepted:  # fmt: skip
    """Retire a served traversal: refit without it, publish a new map version."""
    served = runtime.locate.localizer.traversals
    if name not in served:
        raise ApiError(
            404, "unknown_traversal", f"no served traversal {name!r}", {"served": served}
        )
    if len(served) <= 2:
        raise ApiError(409, "too_few_traversals", "error models need two database traversals")
    return await run_in_threadpool(_start, request, runtime, "retire-traversal", {"name": name})


@router.get("/jobs", response_model=JobList, responses=error_responses(*AUTH, 503))
async def list_jobs(request: Request, _: AdminDep) -> JobList:
    """Every replica's jobs, newest first (the last 50)."""
    return JobList(jobs=[JobOut(**j) for j in await run_in_threadpool(_jobs, request)])


@router.get("/jobs/{job_id}", response_model=JobOut, responses=error_responses(*AUTH, 404, 503))
async def get_job(job_id: str, request: Request, _: AdminDep) -> JobOut:
    """A job's state and progress, whichever replica runs it."""
    job = await run_in_threadpool(_job, request, job_id)
    if job is None:
        raise ApiError(404, "unknown_job", f"no job {job_id!r}")
    return JobOut(**job)


def _jobs(request: Request) -> list[dict[str, Any]]:
    try:
        return list(request.app.state.jobs.jobs())
    except JobStoreUnavailable as exc:
        raise ApiError(503, "job_store_unavailable", str(exc)) from None


def _job(request: Request, job_id: str) -> dict[str, Any] | None:
    try:
        job: dict[str, Any] | None = request.app.state.jobs.get(job_id)
        return job
    except JobStoreUnavailable as exc:
        raise ApiError(503, "job_store_unavailable", str(exc)) from None


def _import_source(root: Path | None, src: str) -> Path:
    """``src`` resolved inside the import root; errors name it relative, never the root."""
    if root is None:
        raise ApiError(
            403, "imports_disabled", "adding traversals over the API needs CREDLOC_IMPORT_ROOT"
        )
    base = root.resolve()
    path = (base / src).resolve()
    if path != base and base not in path.parents:
        raise ApiError(422, "invalid_src", f"src {src!r} is outside the import root")
    if not (path / "poses.csv").is_file():
        raise ApiError(422, "invalid_src", f"src {src!r} is not a folder with a poses.csv")
    return path


@router.get("/map-versions", response_model=MapVersionList, responses=error_responses(*AUTH, 503))
async def map_versions(_: AdminDep, runtime: RuntimeDep) -> MapVersionList:
    """Map versions (which traversals each serves), which is current, which is served here."""
    return await run_in_threadpool(_map_versions, runtime)


def _map_versions(runtime: MapRuntime) -> MapVersionList:
    store = runtime.store
    fitted: dict[str, list[str]] = {}
    for v in store.versions():
        fitted.setdefault(str(store.meta(v).get("map_version")), []).append(v)
    current = store.current()
    versions = [
        MapVersionOut(
            version=mv.version,
            traversals=list(mv.traversals),
            created_at=mv.created_at,
            parent=mv.parent,
            change=mv.change,
            error_model_versions=fitted.get(mv.version, []),
        )  # fmt: skip
        for mv in reversed(list_map_versions(runtime.bundle))
    ]
    return MapVersionList(
        current=store.meta(current).get("map_version") if current else None,
        served=runtime.map_version,
        versions=versions,
    )


@router.get("/error-models", response_model=VersionsOut, responses=error_responses(*AUTH, 503))
async def list_versions(_: AdminDep, runtime: RuntimeDep) -> dict[str, Any]:
    """Error-model versions with their calibration summary and map version; which is served."""
    return await run_in_threadpool(_versions, runtime)


def _versions(runtime: Any) -> dict[str, Any]:
    store = runtime.store
    out = []
    for v in reversed(store.versions()):
        meta = store.meta(v)
        png = (store.path(v) / "reliability.png").is_file()
        out.append({
            "version": v,
            "map_version": meta.get("map_version"),
            "created_at": meta.get("created_at"),
            "traversals": meta.get("traversals"),
            "n_records": meta.get("n_records"),
            "build_seconds": meta.get("build_seconds"),
            "calibration": meta.get("calibration"),
            "reliability_diagram": f"/v1/admin/error-models/{v}/reliability.png" if png else None,
        })  # fmt: skip
    served = runtime.models.version if runtime.models else None
    return {"current": store.current(), "served": served, "served_map_version": runtime.map_version,
            "versions": out}  # fmt: skip


@router.get(
    "/error-models/{version}/reliability.png",
    response_class=FileResponse,
    responses={
        200: {"content": {"image/png": {}}, "description": "the PNG"},
        **error_responses(*AUTH, 404, 503),
    },
)
async def reliability_png(version: str, _: AdminDep, runtime: RuntimeDep) -> FileResponse:
    """The version's leave-one-out reliability diagram."""
    if version not in runtime.store.versions():
        raise ApiError(404, "unknown_version", f"no error-model version {version!r}")
    path = runtime.store.path(version) / "reliability.png"
    if not path.is_file():
        raise ApiError(404, "no_diagram", f"version {version} has no reliability diagram")
    return FileResponse(path, media_type="image/png")
