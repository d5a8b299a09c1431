"""The ASGI app: ``create_app(settings)`` with a lifespan that loads the map once."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from app import __version__
from app.api.errors import install_error_handlers
from app.api.metrics import Metrics, install_metrics
from app.api.routes import health, sessions
from app.config import Settings, get_settings
from app.services.runtime import MapRuntime
from app.services.sessions import SessionDefaults, SessionService
from app.storage.sessions import make_session_store

log = logging.getLogger("credloc")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = make_session_store(settings.session_store, settings.sessions.ttl_seconds)
        app.state.sessions = SessionService(store, session_defaults(settings))
        app.state.runtime = await run_in_threadpool(MapRuntime.load, settings.map_dir)
        try:
            yield
        finally:
            app.state.runtime = None
            store.close()

    app = FastAPI(
        title="credloc",
        version=__version__,
        summary="Visual localization with uncertainty you can trust.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.runtime = None
    app.state.metrics = Metrics()
    install_error_handlers(app)
    install_metrics(app, app.state.metrics)
    app.include_router(health.router)
    app.include_router(sessions.router)
    return app


def session_defaults(settings: Settings) -> SessionDefaults:
    return SessionDefaults(
        gate_level=settings.filter.chi2_level,
        reject_outliers=settings.filter.reject_outliers,
        gsf_components=settings.filter.gsf_components,
    )
