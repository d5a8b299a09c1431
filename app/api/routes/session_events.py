"""Following sessions: the live list (admin) and a session's committed updates as
server-sent events (its history after a revision, then each update as it is committed
on any replica, through the session feed), so a console or a fleet dashboard follows a
vehicle without polling."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from app.api.auth import AdminDep
from app.api.deps import SessionsDep
from app.api.query_params import QueryCheckedRoute
from app.api.replies import SessionEvent, SessionsOut, error_responses
from app.domain.errors import CredlocError
from app.storage.session_feed import GAP

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], route_class=QueryCheckedRoute)
KEEPALIVE_S = 15.0
# An event stream is described per event, as OpenAPI 3.2's itemSchema does (3.1 has no
# field for it; Schemathesis reads itemSchema in 3.1 too, and `schema` beside it as the
# whole stream, a list of events): an `update` event's data is a SessionEvent as JSON, a
# `closed` one's the reason. x-sse-data names the update's data
# for the console's schema check; response_model puts SessionEvent in the components.
_JSON = {"type": "string", "contentMediaType": "application/json"}
EVENT_CONTENT = {
    "schema": {"type": "array", "description": "the stream, read as its events (itemSchema)"},
    "itemSchema": {
        "type": "object",
        "required": ["event", "data"],
        "properties": {
            "id": {"type": "string", "description": "the update's revision"},
            "retry": {"type": "integer", "minimum": 0},
            "event": {"enum": ["update", "closed"]},
            "data": _JSON,
        },
        "oneOf": [
            {
                "properties": {
                    "event": {"const": "update"},
                    "data": {
                        **_JSON,
                        "contentSchema": {"$ref": "#/components/schemas/SessionEvent"},
                    },
                }
            },
            {
                "properties": {
                    "event": {"const": "closed"},
                    "data": {
                        **_JSON,
                        "contentSchema": {
                            "type": "object",
                            "required": ["code", "message"],
                            "properties": {
                                "code": {"type": "string"},
                                "message": {"type": "string"},
                            },
                        },
                    },
                }
            },
        ],
    },
    "x-sse-data": {"$ref": "#/components/schemas/SessionEvent"},
}


class EventStream(StreamingResponse):
    media_type = "text/event-stream"


@router.get("", response_model=SessionsOut, responses=error_responses(401, 403, 503))
async def list_sessions(
    request: Request,
    _: AdminDep,
    sessions: SessionsDep,
    limit: Annotated[int, Query(ge=1, le=10_000, description="at most this many")] = 1000,
) -> SessionsOut:
    """The live sessions, most recently updated first (admin token)."""
    records, more = await run_in_threadpool(sessions.records, limit)
    rows = [{k: getattr(r, k) for k in ("id", "vehicle_id", "filter", "created_at", "updated_at",
             "revision", "n_frames", "last_timestamp")} for r in records]  # fmt: skip
    return SessionsOut.model_validate({"sessions": rows, "truncated": more})


def sse(event: str, data: dict[str, Any], event_id: int | None = None) -> str:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def _start_revision(after: int, last_event_id: str | None) -> int:
    if last_event_id and last_event_id.strip().isdigit():  # a reconnecting EventSource
        return max(after, int(last_event_id))
    return after


async def _events(
    request: Request, sessions: Any, session_id: str, after: int
) -> AsyncIterator[str]:
    feed = request.app.state.feed
    last = after
    async with feed.subscribe(session_id) as queue:  # before the history: nothing falls between

        async def catch_up() -> AsyncIterator[str]:
            nonlocal last
            for e in await run_in_threadpool(sessions.events, session_id, last):
                yield sse("update", e, e["revision"])
                last = e["revision"]

        yield "retry: 2000\n\n"
        async for chunk in catch_up():
            yield chunk
        while True:
            try:
                ev = await asyncio.wait_for(queue.get(), KEEPALIVE_S)
            except TimeoutError:
                try:  # the session may have expired or been deleted meanwhile
                    await run_in_threadpool(sessions.get, session_id)
                except CredlocError as exc:
                    yield sse("closed", {"code": exc.code, "message": exc.message})
                    return
                yield ": keep-alive\n\n"
                continue
            if ev is GAP or ev.get("gap"):  # this stream fell behind: read what it missed
                async for chunk in catch_up():
                    yield chunk
            elif ev["revision"] > last:
                yield sse("update", ev, ev["revision"])
                last = ev["revision"]


@router.get(
    "/{session_id}/events",
    response_model=SessionEvent,
    response_class=EventStream,
    responses={
        200: {
            "description": "text/event-stream: `event: update` with `id:` the revision and "
            "`data:` one SessionEvent (JSON); `event: closed` when the session is gone",
            "content": {"text/event-stream": EVENT_CONTENT},
        },
        **error_responses(404, 503),
    },
)
async def session_events(
    session_id: str,
    request: Request,
    sessions: SessionsDep,
    after_revision: Annotated[int, Query(ge=0, description="start after this revision")] = 0,
    last_event_id: Annotated[
        str | None, Header(description="set by a reconnecting EventSource")
    ] = None,
) -> EventStream:
    """A session's updates as server-sent events: its history after a revision, then live."""
    await run_in_threadpool(sessions.get, session_id)  # 404 / 503 before the stream starts
    start = _start_revision(after_revision, last_event_id)
    return EventStream(
        _events(request, sessions, session_id, start),
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
