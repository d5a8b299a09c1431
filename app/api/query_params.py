"""Unknown query parameters are refused, not ignored.

A route that takes query parameters answers 422 ``invalid_parameters`` (the code of
every other parameter error, with the same ``detail`` shape) to one it does not declare:
a typo (``?limt=5``) or an empty name must not pass silently as the default. Routes
without query parameters are left alone (their schema declares none to refuse, and no
422). Installed once for the whole app (``create_app``), so a route added later gets it.
"""

from __future__ import annotations

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.requests import HTTPConnection

from app.api.errors import ApiError

_DECLARED: dict[int, frozenset[str]] = {}  # per route object: its query parameter names


async def reject_unknown_query(conn: HTTPConnection) -> None:
    """``async``: FastAPI would run a plain function in the thread pool, for every request."""
    route = conn.scope.get("route")
    if not isinstance(route, APIRoute) or not conn.query_params:
        return
    declared = _DECLARED.get(id(route))
    if declared is None:
        declared = _DECLARED[id(route)] = frozenset(_query_names(route.dependant))
    unknown = sorted(set(conn.query_params.keys()) - declared)
    if declared and unknown:
        detail = [{"loc": ["query", name], "msg": f"not a parameter of this route (it takes "
                   f"{', '.join(sorted(declared))})", "type": "unknown_parameter"}
                  for name in unknown]  # fmt: skip
        raise ApiError(422, "invalid_parameters", "request parameters are invalid", detail)


def _query_names(dependant: Dependant) -> set[str]:
    names = {p.alias for p in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names
