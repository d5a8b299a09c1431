"""Unknown query parameters are refused, not ignored.

A route that takes query parameters answers 422 ``invalid_parameters`` (the code of
every other parameter error, with the same ``detail`` shape) to one it does not declare:
a typo (``?limt=5``) or an empty name must not pass silently as the default. Routes
without query parameters are left alone (their schema declares none to refuse, and no
422). Every router is made with ``route_class=QueryCheckedRoute`` (and so is the app's
own, ``create_app``), so a route added later gets it; a test walks the app's routes.

The check wraps the route's handler, not a FastAPI dependency: an app-wide dependency
is a sub-solve of FastAPI's on every request of every route (a few percent of a
session fix's CPU) for a check only routes with query parameters need. It runs where
the dependency did, before the route's own parameters are solved.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.datastructures import QueryParams
from starlette.requests import Request
from starlette.responses import Response

from app.api.errors import ApiError

Handler = Callable[[Request], Coroutine[Any, Any, Response]]


class QueryCheckedRoute(APIRoute):
    """An API route that refuses the query parameters it does not declare."""

    def get_route_handler(self) -> Handler:
        handler = super().get_route_handler()
        declared = frozenset(query_names(self.dependant))
        if not declared:
            return handler

        async def checked(request: Request) -> Response:
            if request.scope.get("query_string"):
                reject_unknown_query(request.query_params, declared)
            return await handler(request)

        return checked


def reject_unknown_query(params: QueryParams, declared: frozenset[str]) -> None:
    unknown = sorted(set(params.keys()) - declared)
    if unknown:
        detail = [{"loc": ["query", name], "msg": f"not a parameter of this route (it takes "
                   f"{', '.join(sorted(declared))})", "type": "unknown_parameter"}
                  for name in unknown]  # fmt: skip
        raise ApiError(422, "invalid_parameters", "request parameters are invalid", detail)


def query_names(dependant: Dependant) -> set[str]:
    names = {p.alias for p in dependant.query_params}
    for sub in dependant.dependencies:
        names |= query_names(sub)
    return names
