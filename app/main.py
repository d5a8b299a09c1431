"""The ASGI app: ``create_app(settings)`` with a lifespan that loads the map once."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from app import __version__
from app.api.errors import install_error_handlers
from app.api.metrics import Metrics, install_metrics
from app.api.routes import admin, health, localize, sessions, stream
from app.api.uploads import BodyLimitMiddleware
from app.config import Settings, get_settings
from app.domain.imageio import ImageLimits
from app.services.localizer import LocalizerConfig
from app.services.rebuild import RebuildManager, cli_command
from app.services.runtime import MapRuntime
from app.services.sessions import SessionDefaults, SessionService
from app.storage.sessions import MemorySessionStore, RedisSessionStore, make_session_store

log = logging.getLogger("credloc")

DESCRIPTION = """
Visual localization with uncertainty you can trust. `POST /v1/localize` an image and get
its position in the map frame (WGS84 when the map has an origin), the matched map image,
the number of verified keypoint matches, and the error model's covariance, confidence
bounds and Gaussian mixture. Sessions fuse a vehicle's stream of frames with a
sigma-point or Gaussian-sum filter.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = session_store(settings)
        app.state.sessions = SessionService(store, session_defaults(settings))
        runtime = await run_in_threadpool(load_runtime, settings)
        app.state.runtime = runtime
        app.state.rebuilds = RebuildManager(
            lambda: cli_command(runtime.bundle.root),
            lambda result: runtime.adopt_rebuild(result.get("version")),
        )
        try:
            yield
        finally:
            app.state.runtime = None
            runtime.close()
            store.close()

    app = FastAPI(title="credloc", version=__version__, description=DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.runtime = None
    app.state.metrics = Metrics()
    install_error_handlers(app)
    install_metrics(app, app.state.metrics)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.limits.max_upload_bytes)
    for module in (health, localize, sessions, stream, admin):
        app.include_router(module.router)
    return app


def session_store(settings: Settings) -> MemorySessionStore | RedisSessionStore:
    s = settings.sessions
    return make_session_store(
        settings.session_store, s.ttl_seconds, s.history_length, s.idempotency_window_s
    )


def load_runtime(settings: Settings) -> MapRuntime:
    return MapRuntime.load(
        settings.map_dir,
        localizer_config(settings),
        image_limits(settings),
        version=settings.error_model_version,
    )


def localizer_config(settings: Settings) -> LocalizerConfig:
    s = settings.localizer
    changes: dict[str, Any] = {"mode": s.mode, "top_n": s.top_n, "limits": image_limits(settings),
                               "feature_cache_mb": s.feature_cache_mb}  # fmt: skip
    if s.query_keypoints is not None:
        changes["query_keypoints"] = s.query_keypoints
    if s.min_inliers is not None:
        changes["min_inliers"] = s.min_inliers
    return LocalizerConfig(**changes)


def image_limits(settings: Settings) -> ImageLimits:
    lim = settings.limits
    return ImageLimits(
        max_bytes=lim.max_upload_bytes, max_pixels=lim.max_pixels, max_side=lim.max_side
    )


def session_defaults(settings: Settings) -> SessionDefaults:
    return SessionDefaults(
        gate_level=settings.filter.chi2_level,
        reject_outliers=settings.filter.reject_outliers,
        restart_after=settings.filter.restart_after,
        gsf_components=settings.filter.gsf_components,
    )
