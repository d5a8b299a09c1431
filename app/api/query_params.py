"""Unknown query parameters are refused, not ignored.

A route that takes query parameters answers 422 ``unknown_query_parameter`` to one it
does not declare: a typo (``?limt=5``) or an empty name must not pass silently as the
default. Routes without query parameters are left alone (their schema declares none to
refuse, and no 422). Installed once for the whole app (``create_app``).
"""

from __future__ import annotations

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.requests import HTTPConnection

from app.api.errors import ApiError

_DECLARED: dict[int, frozenset[str]] = {}  # per route object: its query parameter names


def reject_unknown_query(conn: HTTPConnection) -> None:
    route = conn.scope.get("route")
    if not isinstance(route, APIRoute) or not conn.query_params:
        return
    declared = _DECLARED.get(id(route))
    if declared is None:
        declared = _DECLARED[id(route)] = frozenset(_query_names(route.dependant))
    unknown = sorted(set(conn.query_params.keys()) - declared)
    if declared and unknown:
        raise ApiError(422, "unknown_query_parameter",
                       f"query parameter(s) {unknown} are not parameters of this route",
                       {"unknown": unknown, "declared": sorted(declared)})  # fmt: skip


def _query_names(dependant: Dependant) -> set[str]:
    names = {p.alias for p in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names
