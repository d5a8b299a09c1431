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
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool

from app.api.errors import ApiError, error_body
from app.api.idempotency import KeyText, frame_idempotency
from app.api.routes.sessions import odometry_of, process_frame
from app.api.schemas import OdometryIn, Timestamp
from app.domain.errors import CredlocError

router = APIRouter()
log = logging.getLogger("credloc.stream")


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
    if isinstance(exc, ValueError | KeyError):
        return {"type": "error", "seq": seq, **error_body("invalid_frame", str(exc))}
    log.exception("frame %d failed", seq)
    return {
        "type": "error",
        "seq": seq,
        **error_body("internal_error", "frame failed; see the server log"),
    }


class FrameHeader(BaseModel):
    """A frame's text message; the same bounds as ``/frames`` and ``/fixes``."""

    timestamp: Timestamp
    odometry: OdometryIn | None = None
    idempotency_key: KeyText | None = None


def _header(text: str) -> FrameHeader:
    try:
        head = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"the frame header is not JSON ({exc})") from exc
    if not isinstance(head, dict) or "timestamp" not in head:
        raise ValueError("a frame header is a JSON object with a 'timestamp'")
    return FrameHeader.model_validate(head)  # ValidationError (a ValueError) names the field


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str) -> None:
    app = websocket.app
    sessions, runtime = app.state.sessions, app.state.runtime
    await websocket.accept()
    try:
        await run_in_threadpool(sessions.get, session_id)
    except CredlocError as exc:
        await websocket.send_json(_error_reply(0, exc))
        await websocket.close(code=4404)
        return
    # items: a frame to process (seq, t, odometry, image) or a ready reply (seq, message)
    queue: asyncio.Queue[Any] = asyncio.Queue(app.state.settings.sessions.ws_queue)
    send_lock = asyncio.Lock()

    async def send(msg: dict[str, Any]) -> None:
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
                    await reply_in_order(pending[0], ValueError("header without an image"))
                seq += 1
                pending, skip_image = None, False
                try:
                    pending = (seq, _header(msg["text"]))
                except (ValueError, ValidationError) as exc:
                    skip_image = True
                    await reply_in_order(seq, exc)
                continue
            if skip_image:
                skip_image = False
                continue
            if pending is None:
                seq += 1
                await reply_in_order(seq, ValueError("send the JSON header before each image"))
                continue
            (fseq, head), pending = pending, None
            try:
                queue.put_nowait((fseq, head, msg.get("bytes") or b""))
            except asyncio.QueueFull:
                app.state.metrics.ws_overflow.inc()
                await send({"type": "overflow", "seq": fseq, "timestamp": head.timestamp,
                            "message": f"server queue full ({queue.maxsize} frames): frame not processed, slow down"})  # fmt: skip
    except WebSocketDisconnect:
        pass
    finally:
        # the client is gone: frames still queued cannot be answered
        task.cancel()
