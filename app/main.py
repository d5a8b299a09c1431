"""The ASGI app: ``create_app(settings)`` with a lifespan that loads the map once."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.concurrency import run_in_threadpool

from app import __version__
from app.api.errors import install_error_handlers
from app.api.metrics import Metrics, install_metrics
from app.api.openapi import complete_openapi
from app.api.query_params import QueryCheckedRoute
from app.api.ratelimit import Limit, RateLimiter, RateLimitMiddleware
from app.api.routes import (
    admin,
    error_models,
    health,
    localize,
    map_data,
    metrics_summary,
    session_events,
    sessions,
    stream,
)
from app.api.routes.ui import install_ui
from app.api.uploads import BodyLimitMiddleware
from app.config import Settings, get_settings
from app.domain.imageio import ImageLimits
from app.services.localizer import LocalizerConfig
from app.services.rebuild import JobManager, cli_command, map_scope
from app.services.runtime import MapRuntime, settle_heap
from app.services.sessions import SessionDefaults, SessionService
from app.storage.jobs import make_job_store
from app.storage.session_feed import make_session_feed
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
        feed = app.state.feed = make_session_feed(settings.session_store)
        app.state.sessions = SessionService(store, session_defaults(settings), feed)
        runtime = await run_in_threadpool(load_runtime, settings)
        app.state.runtime = runtime
        jobs = make_job_store(settings.session_store)
        manifest = runtime.bundle.manifest
        app.state.jobs = JobManager(
            jobs,
            map_scope(manifest.name, manifest.created_at),
            cli_command(runtime.root, settings.dask_scheduler),
            lambda result: runtime.adopt_rebuild(result.get("version")),
        )
        settle_heap()  # the map loaded: out of the full collections' way
        try:
            yield
        finally:
            app.state.runtime = None
            runtime.close()
            jobs.close()
            store.close()
            feed.close()

    app = FastAPI(title="credloc", version=__version__, description=DESCRIPTION, lifespan=lifespan)
    app.router.route_class = QueryCheckedRoute  # routes added on the app (the console's)
    app.state.settings = settings
    app.state.runtime = None
    app.state.metrics = Metrics()
    install_error_handlers(app)
    install_metrics(app, app.state.metrics)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.limits.max_upload_bytes)
    if settings.cors_origins:  # off unless origins are named
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins),
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Content-Type", "Idempotency-Key", "Authorization",
                                          settings.rate_limit.api_key_header])  # fmt: skip
    app.state.rate_limiter = rate_limiter(settings)
    app.add_middleware(RateLimitMiddleware, limiter=app.state.rate_limiter)  # outermost
    # sessions first: FastAPI matches routes in order, and a session update is the
    # busiest request (no path of the others overlaps its prefix)
    for module in (sessions, health, localize, stream, admin):
        app.include_router(module.router)
    for module in (map_data, error_models, metrics_summary, session_events):
        app.include_router(module.router)
    if settings.ui.enabled:
        install_ui(app)
    complete_openapi(app)
    return app


def session_store(settings: Settings) -> MemorySessionStore | RedisSessionStore:
    s = settings.sessions
    return make_session_store(
        settings.session_store,
        s.ttl_seconds,
        s.history_length,
        s.idempotency_window_s,
        s.in_progress_lease_s,
    )


def rate_limiter(settings: Settings) -> RateLimiter:
    r = settings.rate_limit
    return RateLimiter(Limit(r.requests_per_s, r.burst, r.key, r.api_key_header.lower(),
                             r.trusted_proxies))  # fmt: skip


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
    if s.torch_threads is not None:
        changes["torch_threads"] = s.torch_threads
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
