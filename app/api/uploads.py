"""Upload limits at the HTTP edge: body size (413) and content types (415)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from fastapi import UploadFile
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import ApiError, error_body
from app.domain.errors import CredlocError
from app.domain.imageio import read_header

if TYPE_CHECKING:
    from app.services.fixes import FixService, Located

# the smallest image the pipeline can take: the condition classifier's statistics need
# at least 2 px across after it shrinks the long side to 160 px (so a long thin strip
# fails like a tiny image); these leave a margin and refuse nothing a camera produces
MIN_IMAGE_SIDE = 16
MAX_IMAGE_ASPECT = 50.0
IMAGE_RULE = (
    f"at least {MIN_IMAGE_SIDE} px per side with the long side at most "
    f"{MAX_IMAGE_ASPECT:g} times the short one (422 image_too_small)"
)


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
    if not levels or any(not 0.0 < c < 1.0 for c in levels):  # NaN fails this too
        raise ApiError(
            422,
            "invalid_parameters",
            f"every confidence level must lie in (0, 1), got {text!r}",
            # JSON has no NaN or infinity: name those as text
            {"levels": [c if math.isfinite(c) else str(c) for c in levels]},
        )
    return levels


def check_image_shape(data: bytes, service: FixService) -> None:
    """422 ``image_too_small`` for an image too small or too thin to localize.

    Only the header is read. Header problems (undecodable, too large, bombs) are left
    to the decoder, which reports them with their own codes.
    """
    try:
        header = read_header(data, service.limits)
    except CredlocError:  # the decoder raises these again, in the documented order
        return
    short, long = sorted((header.width, header.height))
    if short < MIN_IMAGE_SIDE or long > MAX_IMAGE_ASPECT * short:
        raise ApiError(
            422,
            "image_too_small",
            f"image is {header.width}x{header.height}; it needs at least {MIN_IMAGE_SIDE} px "
            f"per side and a long side at most {MAX_IMAGE_ASPECT:g} times the short one",
            {"width": header.width, "height": header.height, "min_side": MIN_IMAGE_SIDE,
             "max_aspect": MAX_IMAGE_ASPECT},
        )  # fmt: skip


def locate_checked(service: FixService, data: bytes, *args: Any) -> Located:
    """``service.locate(data, *args)`` after the image-shape check (which comes after
    the 503 for missing error models, as the other image checks do)."""
    if service.models is not None:
        check_image_shape(data, service)
    return service.locate(data, *args)


def require_multipart(content_type: str | None) -> None:
    if not (content_type or "").lower().startswith("multipart/form-data"):
        raise ApiError(415, "unsupported_media_type", "send the image as multipart/form-data in the field 'image'",
                       {"content_type": content_type})  # fmt: skip
