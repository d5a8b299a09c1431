"""Bearer-token auth for the admin API (token from settings, constant-time compare).

The scheme is declared in the OpenAPI schema (``HTTPBearer``) so clients and schema
fuzzers know these routes need it; the checks and their answers are ours.
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.api.errors import ApiError

bearer = HTTPBearer(auto_error=False, description="CREDLOC_ADMIN_TOKEN")


def require_admin(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> None:
    token = request.app.state.settings.admin_token
    if credentials is None or not credentials.credentials:
        raise ApiError(401, "unauthorized", "admin endpoints need 'Authorization: Bearer <token>'")
    if token is None:
        raise ApiError(403, "forbidden", "the admin API is disabled: set CREDLOC_ADMIN_TOKEN")
    # digests of both: equal lengths, so the comparison time says nothing about the token
    given = hashlib.sha256(credentials.credentials.encode()).digest()
    expected = hashlib.sha256(token.get_secret_value().encode()).digest()
    if not hmac.compare_digest(given, expected):
        raise ApiError(403, "forbidden", "wrong admin token")


AdminDep = Annotated[None, Depends(require_admin)]
