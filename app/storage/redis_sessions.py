"""The Redis session store, shared by replicas.

Keys (``prefix`` is ``credloc:session:``, ``base`` the prefix without its last colon):

* ``{prefix}{id}``: the :class:`SessionRecord` as JSON, with the session's TTL;
* ``{base}-history:{id}``: a list of history entries, oldest first, capped at
  ``history_length`` and expiring with the record;
* ``{base}-idem:{id}:{key}``: the reply given to an idempotency key, kept for
  ``idempotency_window_s``.

An update is an optimistic check-and-set: ``WATCH`` the record, read it (and the key's
stored reply: a key already applied is answered from it and nothing is written), run the
change, then ``MULTI`` / ``SET`` record / ``RPUSH`` + ``LTRIM`` history / ``SET`` key
reply / ``EXEC``. All three are written in one transaction, and a key's reply is only ever
written with the record, so watching the record covers both: two replicas applying the
same key at once commit once, and the loser re-reads and answers the replay. When Redis
does not answer, every call raises :class:`SessionStoreUnavailable` (HTTP 503) within
``timeout_s``; an update that fails so has not been applied, unless the error's detail
says its outcome is unknown (the connection broke during the commit and Redis could not
be asked afterwards). Re-sending such an update with its idempotency key is safe.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from app.domain.errors import SessionConflict, UnknownSession
from app.storage.session_records import (
    Change,
    Committed,
    History,
    Idempotency,
    SessionRecord,
    SessionStoreUnavailable,
    bump,
    page,
    replay_of,
    stamped,
    stored_reply,
)

Mutator = Callable[[SessionRecord], SessionRecord]
Changer = Callable[[SessionRecord], Change]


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
        history_length: int = 1000,
        idempotency_window_s: float = 300.0,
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
        self._base = prefix.rstrip(":")
        self.retries = retries
        self.history_length = history_length
        self.idempotency_window_s = idempotency_window_s
        self._window_ms = max(1, int(idempotency_window_s * 1000))

    def _key(self, session_id: str) -> str:
        return f"{self.prefix}{session_id}"

    def _history_key(self, session_id: str) -> str:
        return f"{self._base}-history:{session_id}"

    def _idem_key(self, session_id: str, key: str) -> str:
        return f"{self._base}-idem:{session_id}:{key}"

    def _unavailable(
        self, exc: Exception, outcome: str = "not_applied", **detail: Any
    ) -> SessionStoreUnavailable:
        what = {
            "not_applied": "nothing was changed; retry when the store is back",
            "unknown": "the connection broke while committing, so the update may or may not "
            "have been applied: re-send it with the same Idempotency-Key (it applies once); "
            "without a key, GET the session and compare its revision",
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
            pipe = self.client.pipeline()
            pipe.delete(self._key(session_id))
            pipe.delete(self._history_key(session_id))
            return int(pipe.execute()[0])

        # a second try finding nothing: the first one deleted it before its reply was lost;
        # the keys' replies expire within the window (a replay to a deleted session is 404)
        if not self._call(delete) and tries[0] == 1:
            raise UnknownSession(f"no session {session_id!r}")

    def update(self, session_id: str, fn: Mutator) -> SessionRecord:
        done = self.commit(session_id, lambda old: Change(fn(old)))
        assert done.record is not None
        return done.record

    def replay(self, session_id: str, idem: Idempotency) -> Committed | None:
        def read() -> list[Any]:
            pipe = self.client.pipeline(transaction=False)
            pipe.exists(self._key(session_id))
            pipe.get(self._idem_key(session_id, idem.key))
            return list(pipe.execute())

        exists, seen = self._call(read)
        if not exists:
            raise UnknownSession(f"no session {session_id!r} (never created, deleted or expired)")
        return None if seen is None else replay_of(session_id, json.loads(seen), idem)

    def commit(self, session_id: str, fn: Changer, idem: Idempotency | None = None) -> Committed:
        key = self._key(session_id)
        ikey = None if idem is None else self._idem_key(session_id, idem.key)
        broken = 0  # connections lost so far (one is retried: a pooled one found dead)
        for _ in range(self.retries):
            new: SessionRecord | None = None  # set once the commit is under way
            change: Change | None = None
            with self.client.pipeline() as pipe:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        raise UnknownSession(f"no session {session_id!r}")
                    if ikey is not None and (seen := pipe.get(ikey)) is not None:
                        assert idem is not None
                        return replay_of(session_id, json.loads(seen), idem)
                    old = SessionRecord.from_json(raw)
                    change = fn(old)
                    pending = bump(old, change.record)
                    pipe.multi()
                    self._write(pipe, pending, change, idem)
                    new = pending
                    pipe.execute()
                    return Committed(session_id, new.revision, change.reply, record=new)
                except self._redis_mod.WatchError as exc:
                    # redis-py also reports a connection broken while watching as WatchError
                    if not isinstance(exc.__context__, self._redis_mod.RedisError):
                        continue  # another replica wrote first: re-read and re-apply
                    lost: Exception = exc.__context__
                except self._redis_mod.RedisError as exc:
                    lost = exc
            if new is not None and change is not None:  # did the commit land before it broke?
                landed = self._landed(key, new, change, idem)
                if isinstance(landed, Committed):
                    return landed
                if landed == "unknown" or not isinstance(lost, self._redis_mod.ConnectionError):
                    # Redis cannot be asked, another write came in between (ours may be
                    # under it), or a timed-out commit may still be running
                    raise self._unavailable(
                        lost, "unknown", revision_if_applied=new.revision
                    ) from lost
            broken += 1
            if broken > 1 or not isinstance(lost, self._redis_mod.ConnectionError):
                raise self._unavailable(lost) from lost
        raise SessionConflict(f"session {session_id!r}: too many concurrent updates, retry")

    def _write(
        self, pipe: Any, new: SessionRecord, change: Change, idem: Idempotency | None
    ) -> None:
        """Queue the record, its history entry and the key's reply (inside MULTI)."""
        pipe.set(self._key(new.id), new.to_json(), px=self.ttl_ms)
        entry = stamped(change, new, idem)
        if entry is not None and self.history_length > 0:
            hkey = self._history_key(new.id)
            pipe.rpush(hkey, json.dumps(entry, separators=(",", ":")))
            pipe.ltrim(hkey, -self.history_length, -1)
            pipe.pexpire(hkey, self.ttl_ms)
        if idem is not None:
            reply = json.dumps(stored_reply(new, change, idem), separators=(",", ":"))
            pipe.set(self._idem_key(new.id, idem.key), reply, px=self._window_ms)

    def _landed(
        self, key: str, new: SessionRecord, change: Change, idem: Idempotency | None
    ) -> Committed | str:
        """After a commit whose reply was lost: the update as committed (the key holds
        our record, or the idempotency key's reply is stored: ours, or a replica's that
        applied the same key), "not_landed" (a revision at most ours that is not ours:
        the one we read, or a competing write that WATCH made ours lose to; or the key
        is gone) or "unknown" (Redis cannot be asked, or a later write may sit on top)."""
        try:
            raw = self.client.get(key)
            seen = None if idem is None else self.client.get(self._idem_key(new.id, idem.key))
        except self._redis_mod.RedisError:
            return "unknown"
        if seen is not None:
            assert idem is not None
            done = replay_of(new.id, json.loads(seen), idem)
            if done.revision != new.revision:
                return done  # another replica applied this key first
            return Committed(new.id, new.revision, change.reply, record=new)
        if raw is None:
            return "not_landed"  # deleted or expired: the retry says unknown session
        if raw == new.to_json().encode():
            return Committed(new.id, new.revision, change.reply, record=new)
        if idem is not None or SessionRecord.from_json(raw).revision <= new.revision:
            # with a key, its reply is written with the record: no reply, no commit
            return "not_landed"
        return "unknown"

    def history(self, session_id: str, after: int = 0, limit: int | None = None) -> History:
        key, hkey = self._key(session_id), self._history_key(session_id)

        def read() -> tuple[int, list[bytes]]:
            with self.client.pipeline() as pipe:
                for _ in range(self.retries):
                    try:
                        pipe.watch(key)  # the record's revision and the list's tail agree
                        raw = pipe.get(key)
                        if raw is None:
                            raise UnknownSession(
                                f"no session {session_id!r} (never created, deleted or expired)"
                            )
                        revision = int(json.loads(raw)["revision"])
                        wanted = min(revision - after, self.history_length)
                        if wanted <= 0:
                            pipe.unwatch()
                            return revision, []
                        pipe.multi()
                        pipe.lrange(hkey, -wanted, -1)
                        return revision, list(pipe.execute()[0])
                    except self._redis_mod.WatchError as exc:
                        if isinstance(exc.__context__, self._redis_mod.RedisError):
                            raise exc.__context__ from exc
                raise SessionConflict(f"session {session_id!r}: too busy to read, retry")

        revision, raw_entries = self._call(read)
        entries = [json.loads(e) for e in raw_entries]
        kept, more = page(entries, after, limit)
        return History(session_id, revision, self.history_length, kept, more)

    def count(self) -> int:
        return int(
            self._call(
                lambda: sum(1 for _ in self.client.scan_iter(match=f"{self.prefix}*", count=500))
            )
        )

    def records(self, limit: int) -> tuple[list[SessionRecord], bool]:
        """Live sessions (SCAN + MGET), most recently updated first, at most ``limit``."""

        def read() -> list[SessionRecord]:
            keys = list(self.client.scan_iter(match=f"{self.prefix}*", count=500))
            out = []
            for i in range(0, len(keys), 500):
                for raw in self.client.mget(keys[i : i + 500]):
                    if raw is not None:  # expired between SCAN and MGET
                        out.append(SessionRecord.from_json(raw))
            return out

        live = sorted(self._call(read), key=lambda r: -r.updated_at)
        return live[:limit], len(live) > limit

    def ping(self) -> bool:
        try:
            return bool(self._call(self.client.ping))
        except SessionStoreUnavailable:
            return False

    def close(self) -> None:
        self.client.close()
