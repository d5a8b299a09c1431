"""Session stores: the per-vehicle filter state, in memory or in Redis.

Both stores offer the same contract (:class:`SessionStore`): ``create``, ``get``,
``delete``, ``count`` and ``update(id, fn)`` — an atomic read-modify-write. ``fn``
receives the current record and returns the new one; if it raises, nothing is
written, so a refused frame never corrupts a session.

* :class:`MemorySessionStore`: one process; a lock per session serialises updates;
  records expire ``ttl`` seconds after their last update.
* :class:`RedisSessionStore`: shared by replicas; optimistic check-and-set
  (``WATCH`` / ``MULTI``) so two replicas updating one session never lose an update;
  the key's TTL is refreshed on every write. A restarted replica finds every session.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

from app.domain.errors import SessionConflict, UnknownSession

SESSION_FORMAT_VERSION = 2  # 2: start_anchor (older replicas refuse, not crash)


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
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str | bytes) -> SessionRecord:
        d = json.loads(text)
        if d.get("format_version", 0) > SESSION_FORMAT_VERSION:
            raise SessionConflict(
                f"session {d.get('id')!r} was written by a newer credloc (format "
                f"{d['format_version']}); this replica supports {SESSION_FORMAT_VERSION}"
            )
        return cls(**d)


Mutator = Callable[[SessionRecord], SessionRecord]


class SessionStore(Protocol):
    def create(self, record: SessionRecord) -> None: ...
    def get(self, session_id: str) -> SessionRecord: ...
    def delete(self, session_id: str) -> None: ...
    def update(self, session_id: str, fn: Mutator) -> SessionRecord: ...
    def count(self) -> int: ...
    def ping(self) -> bool: ...
    def close(self) -> None: ...


def _bump(old: SessionRecord, new: SessionRecord) -> SessionRecord:
    if new.id != old.id:
        raise ValueError("an update must not change the session id")
    return replace(new, revision=old.revision + 1, updated_at=time.time())


class MemorySessionStore:
    """In-process store with TTL expiry (checked lazily on access)."""

    def __init__(self, ttl_seconds: float = 3600.0, clock: Callable[[], float] = time.monotonic):
        self.ttl = ttl_seconds
        self._clock = clock
        self._records: dict[str, tuple[SessionRecord, float]] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def _purge(self) -> None:
        now = self._clock()
        for sid in [s for s, (_, exp) in self._records.items() if exp <= now]:
            del self._records[sid]
            self._locks.pop(sid, None)

    def create(self, record: SessionRecord) -> None:
        with self._guard:
            self._purge()
            if record.id in self._records:
                raise SessionConflict(f"session {record.id!r} already exists")
            self._records[record.id] = (record, self._clock() + self.ttl)
            self._locks[record.id] = threading.Lock()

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
            if self._records.pop(session_id, None) is None:
                raise UnknownSession(f"no session {session_id!r}")
            self._locks.pop(session_id, None)

    def update(self, session_id: str, fn: Mutator) -> SessionRecord:
        self.get(session_id)
        lock = self._locks.get(session_id)
        if lock is None:
            raise UnknownSession(f"no session {session_id!r}")
        with lock:
            old = self.get(session_id)
            new = _bump(old, fn(old))
            with self._guard:
                if session_id not in self._records:
                    raise UnknownSession(f"session {session_id!r} was deleted during the update")
                self._records[session_id] = (new, self._clock() + self.ttl)
            return new

    def count(self) -> int:
        with self._guard:
            self._purge()
            return len(self._records)

    def ping(self) -> bool:
        return True

    def close(self) -> None:
        pass


class RedisSessionStore:
    """Redis-backed store; optimistic check-and-set makes updates safe across replicas."""

    def __init__(
        self,
        url: str,
        ttl_seconds: float = 3600.0,
        prefix: str = "credloc:session:",
        retries: int = 50,
    ):
        import redis

        self._redis_mod = redis
        self.client = redis.Redis.from_url(url, socket_timeout=5.0, socket_connect_timeout=5.0)
        self.ttl_ms = int(ttl_seconds * 1000)
        self.prefix = prefix
        self.retries = retries

    def _key(self, session_id: str) -> str:
        return f"{self.prefix}{session_id}"

    def create(self, record: SessionRecord) -> None:
        if not self.client.set(self._key(record.id), record.to_json(), px=self.ttl_ms, nx=True):
            raise SessionConflict(f"session {record.id!r} already exists")

    def get(self, session_id: str) -> SessionRecord:
        raw = self.client.get(self._key(session_id))
        if raw is None:
            raise UnknownSession(f"no session {session_id!r} (never created, deleted or expired)")
        return SessionRecord.from_json(raw)

    def delete(self, session_id: str) -> None:
        if not self.client.delete(self._key(session_id)):
            raise UnknownSession(f"no session {session_id!r}")

    def update(self, session_id: str, fn: Mutator) -> SessionRecord:
        key = self._key(session_id)
        for _ in range(self.retries):
            with self.client.pipeline() as pipe:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        raise UnknownSession(f"no session {session_id!r}")
                    old = SessionRecord.from_json(raw)
                    new = _bump(old, fn(old))
                    pipe.multi()
                    pipe.set(key, new.to_json(), px=self.ttl_ms)
                    pipe.execute()
                    return new
                except self._redis_mod.WatchError:
                    continue  # another replica wrote first: re-read and re-apply
        raise SessionConflict(f"session {session_id!r}: too many concurrent updates, retry")

    def count(self) -> int:
        return sum(1 for _ in self.client.scan_iter(match=f"{self.prefix}*", count=500))

    def ping(self) -> bool:
        try:
            return bool(self.client.ping())
        except self._redis_mod.RedisError:
            return False

    def close(self) -> None:
        self.client.close()


def make_session_store(spec: str, ttl_seconds: float) -> MemorySessionStore | RedisSessionStore:
    """``memory`` or a ``redis://`` / ``rediss://`` / ``unix://`` URL."""
    if spec == "memory":
        return MemorySessionStore(ttl_seconds)
    if spec.startswith(("redis://", "rediss://", "unix://")):
        return RedisSessionStore(spec, ttl_seconds)
    raise ValueError(f"CREDLOC_SESSION_STORE must be 'memory' or a redis:// URL, got {spec!r}")
