"""Dependency aliases: routes receive the heavy objects the lifespan built.

The getters are ``async``: FastAPI runs a plain ``def`` dependency in the thread pool,
a thread round trip per request for an attribute read."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from app.config import Settings
from app.domain.errors import ModelNotReady
from app.services.runtime import MapRuntime
from app.services.sessions import SessionService


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_runtime(request: Request) -> MapRuntime:
    runtime = getattr(request.app.state, "runtime", None)
    if runtime is None:
        raise ModelNotReady("the map is not loaded yet")
    return runtime


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
RuntimeDep = Annotated[MapRuntime, Depends(get_runtime)]


async def get_sessions(request: Request) -> SessionService:
    return request.app.state.sessions


SessionsDep = Annotated[SessionService, Depends(get_sessions)]
