"""Upload limits at the HTTP edge: body size (413) and content types (415)."""

from __future__ import annotations

from fastapi import UploadFile
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import ApiError, error_body


class BodyLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` with 413, by header or while streaming.

    Checking only Content-Length is not enough (chunked uploads have none), so the
    body is counted as it arrives and the request is cut off at the limit.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await _send_413(send, int(length), self.max_bytes)
            return
        seen = 0
        state = {"started": False, "refused": False}

        async def limited_receive() -> Message:
            nonlocal seen
            if state["refused"]:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # answer now and tell the app the client is gone: parsers that wrap
                    # exceptions (form parsing gives 400) never see the oversized body
                    state["refused"] = True
                    if not state["started"]:
                        state["started"] = True
                        await _send_413(send, seen, self.max_bytes)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            if state["refused"]:
                return  # the 413 went out; drop whatever the app answers to the disconnect
            state["started"] = state["started"] or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not state["refused"]:
                raise


async def _send_413(send: Send, size: int, limit: int) -> None:
    import json

    body = json.dumps(
        error_body(
            "payload_too_large",
            f"request body is over the {limit}-byte limit",
            {"limit_bytes": limit, "received_at_least": size},
        )
    ).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})  # fmt: skip
    await send({"type": "http.response.body", "body": body})


async def read_image(upload: UploadFile, accepted: tuple[str, ...]) -> bytes:
    """The uploaded image's bytes, after the content-type check (415)."""
    ctype = (upload.content_type or "application/octet-stream").split(";")[0].strip().lower()
    if ctype not in accepted:
        raise ApiError(415, "unsupported_media_type", f"image content type {ctype!r} is not accepted",
                       {"accepted": list(accepted)})  # fmt: skip
    data = await upload.read()
    if not data:
        raise ApiError(422, "empty_image", "the uploaded image is empty (zero bytes)")
    return data


def parse_levels(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    if text is None or not text.strip():
        return default
    try:
        levels = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError as exc:
        raise ApiError(
            422, "invalid_parameters", f"levels must be comma-separated numbers, got {text!r}"
        ) from exc
    if not levels or any(not 0.0 < c < 1.0 for c in levels):
        raise ApiError(
            422,
            "invalid_parameters",
            "every confidence level must lie in (0, 1)",
            {"levels": list(levels)},
        )
    return levels


def require_multipart(content_type: str | None) -> None:
    if not (content_type or "").lower().startswith("multipart/form-data"):
        raise ApiError(415, "unsupported_media_type", "send the image as multipart/form-data in the field 'image'",
                       {"content_type": content_type})  # fmt: skip
