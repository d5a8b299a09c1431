"""The OpenAPI schema, completed: the statuses the edge gives every route of a kind, and
links from a created session to what can be done with it.

Both are added to the generated schema rather than to each route, so a route added
later gets them too: an operation with a body can get 400, 413, 415 and 422 (FastAPI's
own 422 model is not what we send: every error is ``ErrorOut``), one with any parameter
422, every one but the probes 429 (rate limits); every operation on ``/v1/sessions/{session_id}...`` is linked from the session's
creation and from each update's reply (clients and stateful schema fuzzing follow them).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from app.api.ratelimit import EXEMPT
from app.api.replies import ERROR_STATUSES

ERROR_REF = {"$ref": "#/components/schemas/ErrorOut"}
SESSION_PATH = "/v1/sessions/{session_id}"


def complete_openapi(app: FastAPI) -> None:
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            for path, ops in schema.get("paths", {}).items():
                for op in ops.values():
                    _declare_edge_errors(op, rate_limited=path not in EXEMPT)
            _link_sessions(schema.get("paths", {}))
            comps = schema.get("components", {}).get("schemas", {})
            for unused in ("HTTPValidationError", "ValidationError"):
                comps.pop(unused, None)
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]


def _declare_edge_errors(op: dict[str, Any], rate_limited: bool) -> None:
    common: tuple[int, ...] = ()
    if "requestBody" in op:
        common = (400, 413, 415, 422)
    elif op.get("parameters"):
        common = (422,)
    common += (429,) if rate_limited else ()
    responses = op.setdefault("responses", {})
    for status in common:
        if str(status) not in responses or "HTTPValidationError" in str(responses[str(status)]):
            responses[str(status)] = {
                "description": ERROR_STATUSES[status],
                "content": {"application/json": {"schema": ERROR_REF}},
            }
    for status, spec in responses.items():
        # every error is JSON (api/errors.py), also on routes that stream another type
        if status[0] in "45" and "application/json" not in spec.get("content", {}):
            spec["content"] = {"application/json": {"schema": ERROR_REF}}
    if "429" in responses:
        responses["429"]["headers"] = {
            "Retry-After": {"description": "seconds", "schema": {"type": "integer"}}
        }


def _link_sessions(paths: dict[str, Any]) -> None:
    targets = {
        f"{method}_{path.removeprefix(SESSION_PATH).strip('/').replace('/', '_') or 'session'}": op
        for path, ops in paths.items()
        if path.startswith(SESSION_PATH)
        for method, op in ops.items()
    }

    def links(field: str) -> dict[str, Any]:
        return {
            name: {"operationId": op["operationId"],
                   "parameters": {"session_id": f"$response.body#/{field}"}}
            for name, op in targets.items()
        }  # fmt: skip

    created = paths.get("/v1/sessions", {}).get("post", {}).get("responses", {}).get("201")
    if created is not None:
        created["links"] = links("id")
    for path in (f"{SESSION_PATH}/fixes", f"{SESSION_PATH}/frames"):
        ok = paths.get(path, {}).get("post", {}).get("responses", {}).get("200")
        if ok is not None:
            ok["links"] = links("session_id")
