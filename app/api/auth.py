"""Bearer-token auth for the admin API (token from settings, constant-time compare)."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from app.api.errors import ApiError


def require_admin(request: Request) -> None:
    token = request.app.state.settings.admin_token
    header = request.headers.get("authorization", "")
    scheme, _, given = header.partition(" ")
    if not header or scheme.lower() != "bearer" or not given:
        raise ApiError(401, "unauthorized", "admin endpoints need 'Authorization: Bearer <token>'")
    if token is None:
        raise ApiError(403, "forbidden", "the admin API is disabled: set CREDLOC_ADMIN_TOKEN")
    if not hmac.compare_digest(given.encode(), token.get_secret_value().encode()):
        raise ApiError(403, "forbidden", "wrong admin token")


AdminDep = Annotated[None, Depends(require_admin)]
