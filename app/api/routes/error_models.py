"""Read-only calibration of the served map's error models (public; the admin routes
stay for admin actions)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from app.api.deps import RuntimeDep
from app.api.errors import ApiError
from app.api.query_params import QueryCheckedRoute
from app.api.replies import ErrorModelsOut, VersionDetailOut, error_responses
from app.services import calibration_views

router = APIRouter(prefix="/v1/error-models", tags=["error models"], route_class=QueryCheckedRoute)


@router.get("", response_model=ErrorModelsOut, responses=error_responses(503))
async def error_models(runtime: RuntimeDep) -> Any:
    """The versions (newest first) with their self-check calibration and warnings."""
    served = runtime.models.version if runtime.models else None
    return await run_in_threadpool(calibration_views.summary, runtime.store, served)


@router.get("/{version}", response_model=VersionDetailOut, responses=error_responses(404, 503))
async def error_model_version(version: str, runtime: RuntimeDep) -> Any:
    """One version: reliability curves and per-traversal sigma_c bounds by n_kpm bin."""
    store, models = runtime.store, runtime.models
    if version not in store.versions():
        raise ApiError(404, "unknown_version", f"no error-model version {version!r}")
    served = models.version if models else None
    loaded = {t: m for t, m in models.models.items()} if models and served == version else None
    return await run_in_threadpool(calibration_views.detail, store, version, served, loaded)
