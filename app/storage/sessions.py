"""Session stores: the per-vehicle filter state, in memory or in Redis.

Both stores offer the same contract (:class:`SessionStore`): ``create``, ``get``,
``delete``, ``count``, ``history`` and ``commit(id, fn, idem)`` — an atomic
read-modify-write. ``fn`` receives the current record and returns a
:class:`~app.storage.session_records.Change` (the new record, its reply and history
entry); if it raises, nothing is written, so a refused frame never corrupts a session.
With an idempotency key, a key already applied within ``idempotency_window_s`` is
answered with its stored reply and ``fn`` is not run (``replay`` asks without
updating). ``begin(id, idem)`` is for an update that is expensive before its commit (a
frame's localization): the stored answer, or a :class:`Claim` on the key that makes a
re-send meanwhile :class:`UpdateInProgress` (409) until ``release`` or its lease ends. ``update(id, fn)`` is ``commit`` for a ``fn`` that returns a bare record.

* :class:`MemorySessionStore`: one process; a lock per session serialises updates;
  records expire ``ttl`` seconds after their last update.
* :class:`~app.storage.redis_sessions.RedisSessionStore`: shared by replicas; optimistic
  check-and-set (a Lua script writes only if the record is still the one read) so two
  replicas updating one session never lose an update, and the record, its history entry
  and the key's reply are written at once.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from app.domain.errors import SessionConflict, UnknownSession
from app.storage.redis_sessions import RedisSessionStore
from app.storage.session_records import (
    SESSION_FORMAT_VERSION,
    Change,
    Claim,
    Committed,
    History,
    Idempotency,
    IdempotencyKeyReused,
    SessionRecord,
    SessionStoreUnavailable,
    UpdateInProgress,
    bump,
    held_by_another,
    page,
    replay_of,
    stamped,
    stored_reply,
)

__all__ = [
    "SESSION_FORMAT_VERSION", "Change", "Claim", "Committed", "History", "Idempotency",
    "IdempotencyKeyReused", "MemorySessionStore", "RedisSessionStore", "SessionRecord",
    "SessionStore", "SessionStoreUnavailable", "UpdateInProgress", "make_session_store",
]  # fmt: skip

Mutator = Callable[[SessionRecord], SessionRecord]
Changer = Callable[[SessionRecord], Change]

HISTORY_LENGTH = 1000  # entries kept per session (setting: sessions.history_length)
IDEMPOTENCY_WINDOW_S = 300.0  # setting: sessions.idempotency_window_s
CLAIM_LEASE_S = 10.0  # setting: sessions.in_progress_lease_s


class SessionStore(Protocol):
    def create(self, record: SessionRecord) -> None: ...
    def get(self, session_id: str) -> SessionRecord: ...
    def delete(self, session_id: str) -> None: ...
    def update(self, session_id: str, fn: Mutator) -> SessionRecord: ...
    def commit(
        self, session_id: str, fn: Changer, idem: Idempotency | None = None
    ) -> Committed: ...
    def replay(self, session_id: str, idem: Idempotency) -> Committed | None: ...
    def begin(self, session_id: str, idem: Idempotency) -> Committed | Claim: ...
    def release(self, claim: Claim) -> None: ...
    def history(self, session_id: str, after: int = 0, limit: int | None = None) -> History: ...
    def count(self) -> int: ...
    def records(self, limit: int) -> tuple[list[SessionRecord], bool]: ...
    def ping(self) -> bool: ...
    def close(self) -> None: ...


class MemorySessionStore:
    """In-process store with TTL expiry (checked lazily on access)."""

    def __init__(
        self,
        ttl_seconds: float = 3600.0,
        clock: Callable[[], float] = time.monotonic,
        history_length: int = HISTORY_LENGTH,
        idempotency_window_s: float = IDEMPOTENCY_WINDOW_S,
        claim_lease_s: float = CLAIM_LEASE_S,
    ):
        self.ttl = ttl_seconds
        self.claim_lease_s = claim_lease_s
        self.history_length = history_length
        self.idempotency_window_s = idempotency_window_s
        self._clock = clock
        self._records: dict[str, tuple[SessionRecord, float]] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._history: dict[str, deque[dict[str, Any]]] = {}
        # session -> key -> (expiry, stored reply)
        self._keys: dict[str, dict[str, tuple[float, dict[str, Any]]]] = {}
        self._claims: dict[tuple[str, str], tuple[float, Claim]] = {}  # -> (expiry, claim)
        self._guard = threading.Lock()

    def _purge(self) -> None:
        now = self._clock()
        for sid in [s for s, (_, exp) in self._records.items() if exp <= now]:
            self._forget(sid)

    def _forget(self, sid: str) -> None:
        self._records.pop(sid, None)
        self._locks.pop(sid, None)
        self._history.pop(sid, None)
        self._keys.pop(sid, None)

    def create(self, record: SessionRecord) -> None:
        with self._guard:
            self._purge()
            if record.id in self._records:
                raise SessionConflict(f"session {record.id!r} already exists")
            self._records[record.id] = (record, self._clock() + self.ttl)
            self._locks[record.id] = threading.Lock()
            self._history[record.id] = deque(maxlen=self.history_length)
            self._keys[record.id] = {}

    def get(self, session_id: str) -> SessionRecord:
        with self._guard:
            self._purge()
            if session_id not in self._records:
                raise UnknownSession(
                    f"no session {session_id!r} (never created, deleted or expired)"
                )
            return self._records[session_id][0]

    def delete(self, session_id: str) -> None:
        with self._guard:
            self._purge()
            if session_id not in self._records:
                raise UnknownSession(f"no session {session_id!r}")
            self._forget(session_id)

    def update(self, session_id: str, fn: Mutator) -> SessionRecord:
        done = self.commit(session_id, lambda old: Change(fn(old)))
        assert done.record is not None
        return done.record

    def replay(self, session_id: str, idem: Idempotency) -> Committed | None:
        self.get(session_id)
        with self._guard:
            keys = self._keys.get(session_id, {})
            hit = keys.get(idem.key)
            if hit is None or hit[0] <= self._clock():
                keys.pop(idem.key, None)
                return None
            return replay_of(session_id, hit[1], idem)

    def begin(self, session_id: str, idem: Idempotency) -> Committed | Claim:
        if (seen := self.replay(session_id, idem)) is not None:
            return seen
        with self._guard:
            now = self._clock()
            held = self._claims.get((session_id, idem.key))
            if held is not None and held[0] > now:
                raise held_by_another(session_id, idem, held[1].digest, held[0] - now)
            claim = Claim(session_id, idem.key, uuid.uuid4().hex, idem.digest)
            self._claims[(session_id, idem.key)] = (now + self.claim_lease_s, claim)
            for k in [k for k, (exp, _) in self._claims.items() if exp <= now]:
                del self._claims[k]
            return claim

    def release(self, claim: Claim) -> None:
        with self._guard:
            held = self._claims.get((claim.session_id, claim.key))
            if held is not None and held[1] == claim:
                del self._claims[(claim.session_id, claim.key)]

    def commit(self, session_id: str, fn: Changer, idem: Idempotency | None = None) -> Committed:
        self.get(session_id)
        lock = self._locks.get(session_id)
        if lock is None:
            raise UnknownSession(f"no session {session_id!r}")
        with lock:
            old = self.get(session_id)
            if idem is not None and (seen := self.replay(session_id, idem)) is not None:
                return seen
            change = fn(old)
            new = bump(old, change.record)
            entry = stamped(change, new, idem)
            with self._guard:
                if session_id not in self._records:
                    raise UnknownSession(f"session {session_id!r} was deleted during the update")
                now = self._clock()
                self._records[session_id] = (new, now + self.ttl)
                if entry is not None and self.history_length > 0:
                    self._history[session_id].append(entry)
                if idem is not None:
                    keys = self._keys[session_id]
                    # insertion order is expiry order (one window): drop from the front
                    while keys and next(iter(keys.values()))[0] <= now:
                        del keys[next(iter(keys))]
                    keys[idem.key] = (
                        now + self.idempotency_window_s,
                        stored_reply(new, change, idem),
                    )
            return Committed(session_id, new.revision, change.reply, record=new)

    def history(self, session_id: str, after: int = 0, limit: int | None = None) -> History:
        record = self.get(session_id)
        with self._guard:
            entries = list(self._history.get(session_id, ()))
        kept, more = page(entries, after, limit)
        return History(session_id, record.revision, self.history_length, kept, more)

    def count(self) -> int:
        with self._guard:
            self._purge()
            return len(self._records)

    def records(self, limit: int) -> tuple[list[SessionRecord], bool]:
        """Live sessions, most recently updated first, at most ``limit``; and whether
        more exist."""
        with self._guard:
            self._purge()
            live = sorted((r for r, _ in self._records.values()), key=lambda r: -r.updated_at)
        return live[:limit], len(live) > limit

    def ping(self) -> bool:
        return True

    def close(self) -> None:
        pass


def make_session_store(
    spec: str,
    ttl_seconds: float,
    history_length: int = HISTORY_LENGTH,
    idempotency_window_s: float = IDEMPOTENCY_WINDOW_S,
    claim_lease_s: float = CLAIM_LEASE_S,
) -> MemorySessionStore | RedisSessionStore:
    """``memory`` or a ``redis://`` / ``rediss://`` / ``unix://`` URL."""
    if spec == "memory":
        return MemorySessionStore(
            ttl_seconds, history_length=history_length,
            idempotency_window_s=idempotency_window_s, claim_lease_s=claim_lease_s,
        )  # fmt: skip
    if spec.startswith(("redis://", "rediss://", "unix://")):
        return RedisSessionStore(
            spec, ttl_seconds, history_length=history_length,
            idempotency_window_s=idempotency_window_s, claim_lease_s=claim_lease_s,
        )  # fmt: skip
    raise ValueError(f"CREDLOC_SESSION_STORE must be 'memory' or a redis:// URL, got {spec!r}")
