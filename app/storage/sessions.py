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
  When Redis does not answer, every call raises :class:`SessionStoreUnavailable`
  (HTTP 503) within ``timeout_s``; an update that fails so has not been applied, unless
  the error's detail says its outcome is unknown (the connection broke during the commit
  and Redis could not be asked afterwards).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

from app.domain.errors import CredlocError, SessionConflict, UnknownSession

SESSION_FORMAT_VERSION = 2  # 2: start_anchor (older replicas refuse, not crash)


class SessionStoreUnavailable(CredlocError):
    """The session store (Redis) does not answer: the request changed nothing (see
    ``detail["outcome"]``) and may be retried once the store is back."""

    code = "session_store_unavailable"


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
    """Redis-backed store; optimistic check-and-set makes updates safe across replicas.

    redis-py's own retries are off: re-sending a ``SET NX``, ``DEL`` or ``EXEC`` whose
    first try landed before the connection broke would report a conflict, an unknown
    session or apply a fix twice. The store retries once itself where that is safe (a
    pooled connection found dead after a Redis restart) and checks a commit whose reply
    was lost.
    """

    def __init__(
        self,
        url: str,
        ttl_seconds: float = 3600.0,
        prefix: str = "credloc:session:",
        retries: int = 50,
        timeout_s: float = 2.0,
    ):
        import redis
        from redis.backoff import NoBackoff
        from redis.retry import Retry

        self._redis_mod = redis
        self.client = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
            retry=Retry(NoBackoff(), 0),
        )  # fmt: skip
        self.ttl_ms = int(ttl_seconds * 1000)
        self.prefix = prefix
        self.retries = retries

    def _key(self, session_id: str) -> str:
        return f"{self.prefix}{session_id}"

    def _unavailable(
        self, exc: Exception, outcome: str = "not_applied", **detail: Any
    ) -> SessionStoreUnavailable:
        what = {
            "not_applied": "nothing was changed; retry when the store is back",
            "unknown": "the connection broke while committing, so the update may or may not "
            "have been applied: GET the session and compare its revision",
        }[outcome]
        return SessionStoreUnavailable(
            f"session store unavailable ({type(exc).__name__}: {exc}); {what}",
            detail={"store": "redis", "outcome": outcome, **detail},
        )

    def _call(self, fn: Callable[[], Any]) -> Any:
        """A command tried again once on a broken connection (a write that must tell a
        retry from a first try counts its calls: ``create``, ``delete``)."""
        for attempt in (0, 1):
            try:
                return fn()
            except self._redis_mod.ConnectionError as exc:
                if attempt:
                    raise self._unavailable(exc) from exc
            except self._redis_mod.RedisError as exc:  # timeout, server error
                raise self._unavailable(exc) from exc
        raise AssertionError("unreachable")

    def create(self, record: SessionRecord) -> None:
        key, value = self._key(record.id), record.to_json()
        tries = [0]

        def set_new() -> bool:
            tries[0] += 1
            return bool(self.client.set(key, value, px=self.ttl_ms, nx=True))

        if self._call(set_new):
            return
        # a second try finding the key: the first one set it before its reply was lost
        if tries[0] > 1 and self._call(lambda: self.client.get(key)) == value.encode():
            return
        raise SessionConflict(f"session {record.id!r} already exists")

    def get(self, session_id: str) -> SessionRecord:
        raw = self._call(lambda: self.client.get(self._key(session_id)))
        if raw is None:
            raise UnknownSession(f"no session {session_id!r} (never created, deleted or expired)")
        return SessionRecord.from_json(raw)

    def delete(self, session_id: str) -> None:
        tries = [0]

        def delete() -> int:
            tries[0] += 1
            return int(self.client.delete(self._key(session_id)))

        # a second try finding nothing: the first one deleted it before its reply was lost
        if not self._call(delete) and tries[0] == 1:
            raise UnknownSession(f"no session {session_id!r}")

    def update(self, session_id: str, fn: Mutator) -> SessionRecord:
        key = self._key(session_id)
        broken = 0  # connections lost so far (one is retried: a pooled one found dead)
        for _ in range(self.retries):
            new: SessionRecord | None = None  # set once the commit is under way
            with self.client.pipeline() as pipe:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        raise UnknownSession(f"no session {session_id!r}")
                    old = SessionRecord.from_json(raw)
                    pending = _bump(old, fn(old))
                    pipe.multi()
                    pipe.set(key, pending.to_json(), px=self.ttl_ms)
                    new = pending
                    pipe.execute()
                    return new
                except self._redis_mod.WatchError as exc:
                    # redis-py also reports a connection broken while watching as WatchError
                    if not isinstance(exc.__context__, self._redis_mod.RedisError):
                        continue  # another replica wrote first: re-read and re-apply
                    lost: Exception = exc.__context__
                except self._redis_mod.RedisError as exc:
                    lost = exc
            if new is not None:  # did the commit land before the connection broke?
                outcome = self._commit_outcome(key, new)
                if outcome == "landed":
                    return new
                if outcome == "unknown" or not isinstance(lost, self._redis_mod.ConnectionError):
                    # Redis cannot be asked, another write came in between (ours may be
                    # under it), or a timed-out commit may still be running
                    raise self._unavailable(
                        lost, "unknown", revision_if_applied=new.revision
                    ) from lost
            broken += 1
            if broken > 1 or not isinstance(lost, self._redis_mod.ConnectionError):
                raise self._unavailable(lost) from lost
        raise SessionConflict(f"session {session_id!r}: too many concurrent updates, retry")

    def _commit_outcome(self, key: str, new: SessionRecord) -> str:
        """After a commit whose reply was lost: "landed" (the key holds our record),
        "not_landed" (it holds a revision at most ours that is not ours: the one we read,
        or a competing write that WATCH made ours lose to; or the key is gone) or
        "unknown" (Redis cannot be asked, or a later write may sit on top of ours)."""
        try:
            raw = self.client.get(key)
        except self._redis_mod.RedisError:
            return "unknown"
        if raw is None:
            return "not_landed"  # deleted or expired: the retry says unknown session
        if raw == new.to_json().encode():
            return "landed"
        if SessionRecord.from_json(raw).revision <= new.revision:
            return "not_landed"
        return "unknown"

    def count(self) -> int:
        return int(
            self._call(
                lambda: sum(1 for _ in self.client.scan_iter(match=f"{self.prefix}*", count=500))
            )
        )

    def ping(self) -> bool:
        try:
            return bool(self._call(self.client.ping))
        except SessionStoreUnavailable:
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
