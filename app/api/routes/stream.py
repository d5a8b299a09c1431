"""WebSocket frame stream for a session: JSON header + binary image, one reply per frame.

Protocol: the client sends a text message ``{"timestamp": t, "odometry": {...}?}``
followed by a binary message with the encoded image. Every text message opens frame
``seq`` (1, 2, ...) and every frame gets exactly one reply, in seq order:
``{"type": "posterior", "seq", ...}`` or ``{"type": "error", "seq", "error": {...}}``.
A bad header is answered with an error and the image after it is skipped; a header
followed by another header instead of an image is answered with an error; an image
without a header opens a frame of its own that is answered with an error.
Frames wait in a bounded queue; a frame that arrives when it is full is answered at
once with ``{"type": "overflow", "seq", ...}`` and not processed (the client is
told, the frame is not silently lost): the one reply that can overtake replies to
earlier, still queued frames.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, ValidationError
from starlette.concurrency import run_in_threadpool

from app.api.errors import ApiError, error_body
from app.api.idempotency import KeyText, frame_idempotency
from app.api.query_params import QueryCheckedRoute
from app.api.ratelimit import limited_body
from app.api.routes.sessions import odometry_of, process_frame
from app.api.schemas import OdometryIn, Timestamp
from app.domain.errors import CredlocError
from app.storage.sessions import SessionStoreUnavailable

router = APIRouter(route_class=QueryCheckedRoute)
log = logging.getLogger("credloc.stream")


class FrameError(ValueError):
    """A message that breaks the stream's protocol (its text is the client's to read; any
    other error is answered ``internal_error`` and logged, never quoted)."""


def _error_reply(seq: int, exc: Exception) -> dict[str, Any]:
    if isinstance(exc, CredlocError):
        return {"type": "error", "seq": seq, **error_body(exc.code, exc.message, exc.detail)}
    if isinstance(exc, ApiError):
        return {"type": "error", "seq": seq, **error_body(exc.code, exc.message, exc.detail)}
    if isinstance(exc, ValidationError):  # a header's fields, named as HTTP names them
        errors = exc.errors(include_url=False)
        detail = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in errors]
        what = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors)
        return {"type": "error", "seq": seq,
                **error_body("invalid_frame", f"bad frame header: {what}", detail)}  # fmt: skip
    if isinstance(exc, FrameError):
        return {"type": "error", "seq": seq, **error_body("invalid_frame", str(exc))}
    log.exception("frame %d failed", seq)
    return {
        "type": "error",
        "seq": seq,
        **error_body("internal_error", "frame failed; see the server log"),
    }


class FrameHeader(BaseModel):
    """A frame's text message; the same bounds as ``/frames`` and ``/fixes``."""

    model_config = ConfigDict(strict=True)

    timestamp: Timestamp
    odometry: OdometryIn | None = None
    idempotency_key: KeyText | None = None


def _limited(limiter: Any, wait: float) -> ApiError:
    err = limited_body(limiter.limit, wait)["error"]
    return ApiError(429, "rate_limited", err["message"], err["detail"])


def _header(text: str, max_bytes: int) -> FrameHeader:
    if len(text) > max_bytes or len(text.encode()) > max_bytes:
        raise FrameError(f"the frame header is over {max_bytes} bytes")
    try:
        head = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FrameError(f"the frame header is not JSON ({exc})") from exc
    if not isinstance(head, dict) or "timestamp" not in head:
        raise FrameError("a frame header is a JSON object with a 'timestamp'")
    return FrameHeader.model_validate(head)  # ValidationError (a ValueError) names the field


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str) -> None:
    app = websocket.app
    sessions, runtime = app.state.sessions, app.state.runtime
    limits, limiter = app.state.settings.limits, app.state.rate_limiter
    client = limiter.client_of(websocket.client.host if websocket.client else None,
                               websocket.scope.get("headers", []))  # fmt: skip
    await websocket.accept()
    if limiter.enabled and (wait := limiter.take(client)) > 0:
        await websocket.send_json(_error_reply(0, _limited(limiter, wait)))
        await websocket.close(code=1013)  # try again later
        return
    try:
        await run_in_threadpool(sessions.get, session_id)
    except CredlocError as exc:
        if isinstance(exc, SessionStoreUnavailable):
            app.state.metrics.observe_store_error(exc)
        await websocket.send_json(_error_reply(0, exc))
        await websocket.close(code=4404)
        return
    # items: a frame to process (seq, t, odometry, image) or a ready reply (seq, message)
    queue: asyncio.Queue[Any] = asyncio.Queue(app.state.settings.sessions.ws_queue)
    send_lock = asyncio.Lock()

    async def send(msg: dict[str, Any]) -> None:
        if msg.get("seq"):  # a frame's reply (seq 0 is the connection's own error)
            app.state.metrics.ws_frames.labels(msg["type"]).inc()
        async with send_lock:
            await websocket.send_json(msg)

    async def worker() -> None:
        while (item := await queue.get()) is not None:
            if len(item) == 2:  # an error decided on arrival, kept in order
                await send(item[1])
                continue
            seq, head, data = item
            try:
                await send(await frame_reply(seq, head, data))
            except Exception as exc:  # one bad frame must not end the stream
                if isinstance(exc, SessionStoreUnavailable):
                    app.state.metrics.observe_store_error(exc)
                await send(_error_reply(seq, exc))

    async def frame_reply(seq: int, head: FrameHeader, data: bytes) -> dict[str, Any]:
        idem = frame_idempotency(head.idempotency_key, head.timestamp, head.odometry, data)
        odo = odometry_of(head.odometry, head.timestamp)
        runtime.maybe_follow_current()
        done, located = await run_in_threadpool(
            process_frame, sessions, runtime, session_id, data, head.timestamp, odo, idem
        )
        if located is None:
            app.state.metrics.idempotent_replays.inc()
        else:
            app.state.metrics.observe_located(located)
        reply = {"session_id": done.session_id, "revision": done.revision, **done.reply}
        return {
            "type": "posterior",
            "seq": seq,
            **reply,
            **({"replayed": True} if done.replayed else {}),
        }

    async def reply_in_order(seq: int, exc: Exception) -> None:
        await queue.put((seq, _error_reply(seq, exc)))  # waits behind queued frames

    task = asyncio.create_task(worker())
    seq = 0
    pending: tuple[int, FrameHeader] | None = None  # a good header waiting for its image
    skip_image = False  # the image after a bad header belongs to an answered frame
    try:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                break
            if msg.get("text") is not None:
                if pending is not None:
                    await reply_in_order(pending[0], FrameError("header without an image"))
                seq += 1
                pending, skip_image = None, False
                try:
                    if limiter.enabled and (wait := limiter.take(client)) > 0:
                        raise _limited(limiter, wait)
                    pending = (seq, _header(msg["text"], limits.max_ws_text_bytes))
                except (FrameError, ValidationError, ApiError) as exc:
                    skip_image = True
                    await reply_in_order(seq, exc)
                continue
            if skip_image:
                skip_image = False
                continue
            if pending is None:
                seq += 1
                await reply_in_order(seq, FrameError("send the JSON header before each image"))
                continue
            (fseq, head), pending = pending, None
            data = msg.get("bytes") or b""
            if len(data) > limits.max_upload_bytes:
                await reply_in_order(fseq, ApiError(413, "payload_too_large",
                    f"the image is over the {limits.max_upload_bytes}-byte limit",
                    {"limit_bytes": limits.max_upload_bytes, "received": len(data)}))  # fmt: skip
                continue
            try:
                queue.put_nowait((fseq, head, data))
            except asyncio.QueueFull:
                app.state.metrics.ws_overflow.inc()
                await send({"type": "overflow", "seq": fseq, "timestamp": head.timestamp,
                            "message": f"server queue full ({queue.maxsize} frames): frame not processed, slow down"})  # fmt: skip
    except WebSocketDisconnect:
        pass
    finally:
        # the client is gone: frames still queued cannot be answered
        task.cancel()
