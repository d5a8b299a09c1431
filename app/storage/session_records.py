"""What a session store keeps: the record, an update's change, its history entry and the
idempotency key that makes a re-sent update a replay.

An update (``SessionStore.commit``) writes three things at once: the new
:class:`SessionRecord`, one history entry (``history`` on the :class:`Change`, with the
revision, commit time and idempotency key added by the store) and, when the client sent
an :class:`Idempotency` key, the reply it was given. A re-send with that key within the
store's window is answered with the stored reply and changes nothing.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, fields, replace
from typing import Any

import pydantic_core

from app.domain.errors import CredlocError, SessionConflict

SESSION_FORMAT_VERSION = 2  # 2: start_anchor (older replicas refuse, not crash)


class SessionStoreUnavailable(CredlocError):
    """The session store (Redis) does not answer: the request changed nothing (see
    ``detail["outcome"]``) and may be retried once the store is back."""

    code = "session_store_unavailable"


class IdempotencyKeyReused(CredlocError):
    """An idempotency key sent again with a different request body."""

    code = "idempotency_key_reused"


class UpdateInProgress(CredlocError):
    """A re-send of an update whose first request is still being processed (a frame
    still being localized): answered 409 with ``Retry-After`` instead of doing the work
    twice. ``retry_after_s``: when to ask again."""

    code = "idempotency_key_in_progress"

    def __init__(self, message: str, detail: Any = None, retry_after_s: int = 1) -> None:
        super().__init__(message, detail=detail)
        self.retry_after_s = retry_after_s


@dataclass(frozen=True, slots=True)
class SessionRecord:
    """One vehicle's session: its filter configuration and serialized belief."""

    id: str
    vehicle_id: str
    filter: str  # "spf" | "gsf"
    options: dict[str, Any]
    created_at: float
    updated_at: float
    revision: int = 0
    last_timestamp: float | None = None
    n_frames: int = 0
    state: dict[str, Any] | None = None  # the filter's to_dict(); None before the first fix
    last: dict[str, Any] | None = None  # the last update's summary, for GET
    # the first fix of a start without a heading, until the fixes have moved
    # (``filters/start.py``); None when the heading is known
    start_anchor: dict[str, Any] | None = None
    format_version: int = SESSION_FORMAT_VERSION
    stats: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        # the fields hold JSON data already: a shallow dict, not ``asdict``'s recursive
        # deep copy (a quarter of a fix's CPU before)
        d = {name: getattr(self, name) for name in _RECORD_FIELDS}
        return json_text(d)

    @classmethod
    def from_json(cls, text: str | bytes) -> SessionRecord:
        d = json.loads(text)
        if d.get("format_version", 0) > SESSION_FORMAT_VERSION:
            raise SessionConflict(
                f"session {d.get('id')!r} was written by a newer credloc (format "
                f"{d['format_version']}); this replica supports {SESSION_FORMAT_VERSION}"
            )
        return cls(**d)


_RECORD_FIELDS = tuple(f.name for f in fields(SessionRecord))


def json_text(data: Any) -> str:
    """Compact JSON of JSON data (dicts with string keys, lists, numbers, strings).

    pydantic_core's encoder, not ``json.dumps``: a session record (two 5x5 covariances,
    the last reply) takes it ~50 us against ~310 us, and an update writes a record, a
    reply, a history entry and a feed event. Floats are written shortest-round-trip,
    so ``json.loads`` gives back the same values; NaN and infinities as ``json.dumps``
    writes them. Text it refuses (a lone surrogate) goes through ``json.dumps``."""
    try:
        return pydantic_core.to_json(data).decode()
    except pydantic_core.PydanticSerializationError:
        return json.dumps(data, separators=(",", ":"))


@dataclass(frozen=True, slots=True)
class Idempotency:
    """A client's key for one update and a digest of what it asked (the request body)."""

    key: str
    digest: str


@dataclass(frozen=True, slots=True)
class Claim:
    """An update's hold on its idempotency key while it is processed: a re-send meanwhile
    is :class:`UpdateInProgress`. Released when the update ends; a holder that dies
    lets it expire after the store's lease."""

    session_id: str
    key: str
    token: str
    digest: str


@dataclass(frozen=True, slots=True)
class Change:
    """What an update writes: the new record, the reply to store for a re-send, and the
    history entry (None: the update leaves no entry)."""

    record: SessionRecord
    reply: dict[str, Any] = field(default_factory=dict)
    history: dict[str, Any] | None = None


@dataclass(frozen=True, slots=True)
class Committed:
    """An update's outcome: the revision it made and its reply. ``replayed``: the key had
    been applied before and this is the stored answer (``record`` is then None)."""

    session_id: str
    revision: int
    reply: dict[str, Any]
    record: SessionRecord | None = None
    replayed: bool = False


@dataclass(frozen=True, slots=True)
class History:
    """A session's update history: entries in revision order, oldest first."""

    session_id: str
    revision: int  # the session's current revision
    capacity: int  # entries kept per session (the oldest are dropped beyond it)
    entries: list[dict[str, Any]]
    more: bool = False  # entries after the last one returned were left out (limit)


def bump(old: SessionRecord, new: SessionRecord) -> SessionRecord:
    if new.id != old.id:
        raise ValueError("an update must not change the session id")
    return replace(new, revision=old.revision + 1, updated_at=time.time())


def stamped(change: Change, new: SessionRecord, idem: Idempotency | None) -> dict[str, Any] | None:
    """The history entry as stored: the change's own fields after revision, commit time
    and key."""
    if change.history is None:
        return None
    return {
        "revision": new.revision,
        "committed_at": new.updated_at,
        "idempotency_key": None if idem is None else idem.key,
        **change.history,
    }


def stored_reply(new: SessionRecord, change: Change, idem: Idempotency) -> dict[str, Any]:
    """What a re-send with ``idem`` is answered (kept for the store's window)."""
    return {"digest": idem.digest, "revision": new.revision, "reply": change.reply}


def replay_of(session_id: str, stored: dict[str, Any], idem: Idempotency) -> Committed:
    """The stored answer for a re-sent key; the same key with another body is refused."""
    if stored["digest"] != idem.digest:
        raise IdempotencyKeyReused(
            f"idempotency key {idem.key!r} was used for a different request to this session; "
            "use a new key for a new update",
            detail={"idempotency_key": idem.key, "revision": stored["revision"]},
        )
    return Committed(session_id, int(stored["revision"]), stored["reply"], replayed=True)


def held_by_another(
    session_id: str, idem: Idempotency, digest: str, remaining_s: float
) -> CredlocError:
    """The error for a key another request holds: 422 if it holds it for another body,
    else in progress: ask again in a second (about a localization's time; the holder's
    lease, after which a re-send does the work itself, is in the detail)."""
    if digest != idem.digest:
        return IdempotencyKeyReused(
            f"idempotency key {idem.key!r} is being used for a different request to this "
            "session; use a new key for a new update",
            detail={"idempotency_key": idem.key},
        )
    retry = 1
    return UpdateInProgress(
        f"an update with idempotency key {idem.key!r} is still being processed for session "
        f"{session_id!r}; re-send it in {retry} s to get its answer",
        detail={
            "idempotency_key": idem.key,
            "retry_after_s": retry,
            "lease_remaining_s": round(max(0.0, remaining_s), 3),
        },  # fmt: skip
        retry_after_s=retry,
    )


def page(
    entries: list[dict[str, Any]], after: int, limit: int | None
) -> tuple[list[dict[str, Any]], bool]:
    """Entries with a revision above ``after``, at most ``limit`` of them (oldest first),
    and whether more were left out."""
    kept = [e for e in entries if e["revision"] > after]
    if limit is not None and len(kept) > limit:
        return kept[:limit], True
    return kept, False
