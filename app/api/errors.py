"""Domain errors -> HTTP, in one place. Every error body is
``{"error": {"code", "message", "detail"}}``."""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import iter_route_contexts
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from app.config import REPO_ROOT
from app.domain import errors as de
from app.domain.filters.config import FilterStateError
from app.storage.bundle import BundleError
from app.storage.sessions import IdempotencyKeyReused, SessionStoreUnavailable, UpdateInProgress

log = logging.getLogger("credloc.api")
# routes whose body is a multipart upload: anything else sent there is 415, not 422
MULTIPART_PATHS = re.compile(r"/v1/localize|/v1/sessions/[^/]+/frames")
# routes whose body is JSON: a body sent as another type is 415, not "not an object"
JSON_PATHS = re.compile(r"/v1/sessions|/v1/sessions/[^/]+/fixes")


def _is_json(content_type: str) -> bool:
    main = content_type.split(";")[0].strip().lower()
    return main == "application/json" or main.endswith("+json")


STATUS_BY_ERROR: list[tuple[type[Exception], int]] = [
    (de.DecompressionBomb, 422),
    (de.ImageTooLarge, 422),
    (de.ImageDecodeError, 422),
    (de.UnknownSession, 404),
    (de.UnknownTraversal, 404),
    (de.SessionConflict, 409),
    (de.InvalidInput, 422),
    (IdempotencyKeyReused, 422),
    (UpdateInProgress, 409),
    (FilterStateError, 422),
    (de.ModelNotReady, 503),
    (SessionStoreUnavailable, 503),
    (BundleError, 503),
]


class ApiError(Exception):
    """An error raised at the HTTP edge itself (size, content type, auth)."""

    def __init__(self, status: int, code: str, message: str, detail: Any = None) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.detail = status, code, message, detail


# server directories named in no error body (the map's, the install's): a message that
# quotes a path (a bundle or model file problem) says <map>/... instead
_REDACTED: dict[str, str] = {}


def redact_paths_under(root: Path, name: str) -> None:
    for form in {str(root), str(root.resolve())}:
        if len(form) > 1:
            _REDACTED[form] = name


def _redact(value: Any) -> Any:
    if isinstance(value, str):
        for root in sorted(_REDACTED, key=len, reverse=True):
            value = value.replace(root, _REDACTED[root])
        return value
    if isinstance(value, dict):
        return {k: _redact(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_redact(v) for v in value]
    return value


def error_body(code: str, message: str, detail: Any = None) -> dict[str, Any]:
    return {"error": {"code": code, "message": _redact(message), "detail": _redact(detail)}}


def _status_for(exc: Exception) -> int:
    for cls, status in STATUS_BY_ERROR:
        if isinstance(exc, cls):
            return status
    return 500


def _method_not_allowed(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    """405 with ``Allow`` naming every method the path takes. Starlette's names only the
    first route whose path matched (``PUT /v1/sessions`` said POST, not GET and POST:
    the list and the create are two routes)."""
    allowed: set[str] = set()
    # FastAPI nests included routers: their routes flattened, as the OpenAPI schema has them
    for route in iter_route_contexts(request.app.routes):
        match, _ = route.matches(request.scope)
        if match == Match.PARTIAL:  # the path matched, the method did not
            allowed |= set(getattr(route, "methods", None) or ())
    if not allowed:  # no route's path matched: a mount (the console's static files)
        given = (exc.headers or {}).get("Allow", "GET, HEAD")
        allowed = {m.strip() for m in given.split(",") if m.strip()}
    methods = sorted(allowed)
    body = error_body("method_not_allowed",
                      f"{request.method} is not a method of {request.url.path}; it takes "
                      f"{', '.join(methods)}", {"allowed": methods})  # fmt: skip
    return JSONResponse(body, 405, {"Allow": ", ".join(methods)})


def install_error_handlers(app: FastAPI) -> None:
    redact_paths_under(app.state.settings.map_dir, "<map>")
    redact_paths_under(REPO_ROOT, "<install>")

    @app.exception_handler(ApiError)
    async def _api(_: Request, exc: ApiError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse(error_body(exc.code, exc.message, exc.detail), exc.status, headers)

    @app.exception_handler(de.CredlocError)
    async def _domain(request: Request, exc: de.CredlocError) -> JSONResponse:
        if isinstance(exc, SessionStoreUnavailable):
            request.app.state.metrics.observe_store_error(exc)
        headers = None
        if isinstance(exc, UpdateInProgress):
            headers = {"Retry-After": str(exc.retry_after_s)}
        return JSONResponse(
            error_body(exc.code, exc.message, exc.detail), _status_for(exc), headers
        )

    @app.exception_handler(BundleError)
    async def _bundle(_: Request, exc: BundleError) -> JSONResponse:
        log.error("map bundle unreadable while serving: %s", exc)  # the path is for the log
        return JSONResponse(error_body("map_unavailable", "the map bundle cannot be read; see the server log",
                                       {"kind": type(exc).__name__}), 503)  # fmt: skip

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        ctype = request.headers.get("content-type", "")
        if MULTIPART_PATHS.fullmatch(request.url.path) and not ctype.lower().startswith(
            "multipart/form-data"
        ):
            return JSONResponse(
                error_body("unsupported_media_type", "send the image as multipart/form-data in the field 'image'",
                           {"content_type": ctype or None}),
                415,
            )  # fmt: skip
        body_errors = any(tuple(e.get("loc", ())) == ("body",) for e in exc.errors())
        if JSON_PATHS.fullmatch(request.url.path) and body_errors and not _is_json(ctype):
            return JSONResponse(
                error_body("unsupported_media_type", "send the body as JSON with content-type application/json",
                           {"content_type": ctype or None}),
                415,
            )  # fmt: skip
        detail = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg"), "type": e.get("type")}
            for e in exc.errors()
        ]
        return JSONResponse(
            error_body("invalid_parameters", "request parameters are invalid", detail), 422
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 405:
            return _method_not_allowed(request, exc)
        code = {404: "not_found"}.get(exc.status_code, "http_error")
        return JSONResponse(error_body(code, str(exc.detail)), exc.status_code, exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return JSONResponse(error_body("internal_error", "internal error; see the server log"), 500)
