"""Operator endpoints: rebuild error models in the background, list versions, jobs."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, status
from fastapi.responses import FileResponse, JSONResponse
from starlette.concurrency import run_in_threadpool

from app.api.auth import AdminDep
from app.api.deps import RuntimeDep
from app.api.errors import ApiError
from app.api.replies import JobOut, RebuildStarted, VersionsOut, error_responses
from app.services.rebuild import JobBusy

router = APIRouter(prefix="/v1/admin", tags=["admin"])


AUTH = (401, 403)


@router.post(
    "/error-models/rebuild",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=RebuildStarted,
    responses=error_responses(*AUTH, 409, 503),
)
async def rebuild(request: Request, _: AdminDep, runtime: RuntimeDep) -> Any:
    """Start an error-model rebuild (cross-validation + fit) outside the request path."""
    if runtime.store.is_locked():  # a rebuild started on another replica of this map
        raise ApiError(409, "rebuild_in_progress",
                       "another process (replica) is rebuilding this map's error models")  # fmt: skip
    try:
        job = request.app.state.rebuilds.start()
    except JobBusy as busy:
        return JSONResponse(
            {
                "error": {
                    "code": "rebuild_in_progress",
                    "message": str(busy),
                    "detail": busy.job.to_dict(),
                }
            },
            409,
        )
    return {"job_id": job.id, "state": job.state, "status_url": f"/v1/admin/jobs/{job.id}"}


@router.get("/jobs/{job_id}", response_model=JobOut, responses=error_responses(*AUTH, 404))
async def get_job(job_id: str, request: Request, _: AdminDep) -> Any:
    """A rebuild job's state and progress."""
    job = request.app.state.rebuilds.get(job_id)
    if job is None:
        raise ApiError(404, "unknown_job", f"no job {job_id!r} on this replica")
    return job.to_dict()


@router.get("/error-models", response_model=VersionsOut, responses=error_responses(*AUTH, 503))
async def list_versions(_: AdminDep, runtime: RuntimeDep) -> Any:
    """Error-model versions with their calibration summary; which one is served."""
    return await run_in_threadpool(_versions, runtime)


def _versions(runtime: Any) -> dict[str, Any]:
    store = runtime.store
    out = []
    for v in reversed(store.versions()):
        meta = store.meta(v)
        png = (store.path(v) / "reliability.png").is_file()
        out.append({
            "version": v,
            "created_at": meta.get("created_at"),
            "traversals": meta.get("traversals"),
            "n_records": meta.get("n_records"),
            "build_seconds": meta.get("build_seconds"),
            "calibration": meta.get("calibration"),
            "reliability_diagram": f"/v1/admin/error-models/{v}/reliability.png" if png else None,
        })  # fmt: skip
    served = runtime.models.version if runtime.models else None
    return {"current": store.current(), "served": served, "versions": out}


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
