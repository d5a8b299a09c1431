"""Idempotency keys at the HTTP edge: the ``Idempotency-Key`` header (and the WebSocket
header's ``idempotency_key``) and the digest of what the client asked.

A re-send with a key already applied to the session is answered with the first reply
(same revision) and changes nothing; the same key with another body is 422. The digest
covers what the update depends on, canonically: a fix's validated JSON, a frame's
timestamp, odometry and image bytes. A frame sent over the WebSocket and re-sent to
``/frames`` (or the other way) with the same key is the same update.
"""

from __future__ import annotations

import hashlib
from typing import Annotated

from fastapi import Header
from pydantic import Field

from app.api.schemas import FixIn, OdometryIn
from app.storage.sessions import Idempotency

KEY_PATTERN = r"^[\x21-\x7e]+$"  # visible ASCII: a header value without spaces
KEY_MAX = 255

KeyText = Annotated[
    str,
    Field(
        min_length=1,
        max_length=KEY_MAX,
        pattern=KEY_PATTERN,
        description="a client-chosen key per update (e.g. a UUID), 1-255 visible ASCII "
        "characters; a re-send with it returns the first answer",
    ),
]
IdempotencyKeyHeader = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=KEY_MAX,
        pattern=KEY_PATTERN,
        description="a client-chosen key per update (e.g. a UUID): a re-send with the same "
        "key within the session store's window returns the first answer (same revision, "
        "header Idempotent-Replayed: true) and changes nothing; the same key with another "
        "body is 422 idempotency_key_reused",
    ),
]
REPLAYED_HEADER = "Idempotent-Replayed"


def fix_idempotency(key: str | None, fix: FixIn) -> Idempotency | None:
    if key is None:
        return None
    body = fix.model_dump_json().encode()
    return Idempotency(key, hashlib.sha256(b"fix\0" + body).hexdigest())


def frame_idempotency(
    key: str | None, timestamp: float, odometry: OdometryIn | None, image: bytes
) -> Idempotency | None:
    if key is None:
        return None
    odo = (odometry or OdometryIn()).model_dump_json().encode()
    h = hashlib.sha256(b"frame\0" + repr(float(timestamp)).encode() + b"\0" + odo + b"\0")
    h.update(image)
    return Idempotency(key, h.hexdigest())
