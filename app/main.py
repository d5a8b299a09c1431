"""The ASGI app: ``create_app(settings)`` with a lifespan that loads the map once."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from app import __version__
from app.api.errors import install_error_handlers
from app.api.routes import health
from app.config import Settings, get_settings
from app.services.runtime import MapRuntime

log = logging.getLogger("credloc")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.runtime = await run_in_threadpool(MapRuntime.load, settings.map_dir)
        yield
        app.state.runtime = None

    app = FastAPI(
        title="credloc",
        version=__version__,
        summary="Visual localization with uncertainty you can trust.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.runtime = None
    install_error_handlers(app)
    app.include_router(health.router)
    return app
