"""Dependency aliases: routes receive the heavy objects the lifespan built."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from app.config import Settings
from app.domain.errors import ModelNotReady
from app.services.runtime import MapRuntime
from app.services.sessions import SessionService


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_runtime(request: Request) -> MapRuntime:
    runtime = getattr(request.app.state, "runtime", None)
    if runtime is None:
        raise ModelNotReady("the map is not loaded yet")
    return runtime


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
RuntimeDep = Annotated[MapRuntime, Depends(get_runtime)]


def get_sessions(request: Request) -> SessionService:
    return request.app.state.sessions


SessionsDep = Annotated[SessionService, Depends(get_sessions)]
