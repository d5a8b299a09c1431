"""The Redis session store, shared by replicas.

Keys (``prefix`` is ``credloc:session:``, ``base`` the prefix without its last colon):

* ``{prefix}{id}``: the :class:`SessionRecord` as JSON, with the session's TTL;
* ``{base}-history:{id}``: a list of history entries, oldest first, capped at
  ``history_length`` and expiring with the record;
* ``{base}-idem:{id}:{key}``: the reply given to an idempotency key, kept for
  ``idempotency_window_s``;
* ``{base}-claim:{id}:{key}``: a key held by the request processing it (a frame being
  localized, :meth:`RedisSessionStore.begin`), for at most ``claim_lease_s``.

An update is an optimistic check-and-set in two round trips: one pipelined read of the
record and the key's stored reply (a key already applied is answered from it and
nothing is written), the change computed here, then one Lua script (:data:`COMMIT`) that
writes only if the record is still the one read: the record, its history entry (``RPUSH``
+ ``LTRIM``) and the key's reply, atomically. A key's reply is only ever written with the
record, so comparing the record covers both: two replicas applying the same key at once
commit once, and the loser re-reads and answers the replay. When Redis
does not answer, every call raises :class:`SessionStoreUnavailable` (HTTP 503) within
``timeout_s``; an update that fails so has not been applied, unless the error's detail
says its outcome is unknown (the connection broke during the commit and Redis could not
be asked afterwards). Re-sending such an update with its idempotency key is safe.
"""

from __future__ import annotations

import json
import threading
import uuid
from collections.abc import Callable
from typing import Any

from app.domain.errors import SessionConflict, UnknownSession
from app.storage.session_records import (
    Change,
    Claim,
    Committed,
    History,
    Idempotency,
    SessionRecord,
    SessionStoreUnavailable,
    bump,
    held_by_another,
    json_text,
    page,
    replay_of,
    stamped,
    stored_reply,
)

Mutator = Callable[[SessionRecord], SessionRecord]
Changer = Callable[[SessionRecord], Change]
# KEYS: record, key reply, key claim. ARGV: the claim's value (token and digest), its
# lease (ms). Returns {0} (no session), {1, reply} (the key was applied), {2} (claimed)
# or {3, claim, ms left} (another request holds the key).
BEGIN = """
if redis.call('EXISTS', KEYS[1]) == 0 then return {0} end
local seen = redis.call('GET', KEYS[2])
if seen then return {1, seen} end
if redis.call('SET', KEYS[3], ARGV[1], 'NX', 'PX', ARGV[2]) then return {2} end
return {3, redis.call('GET', KEYS[3]), redis.call('PTTL', KEYS[3])}
"""
# KEYS: key claim. ARGV: the claim's value. Deletes the claim if it is still this one.
RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""
# the (channel, message) a commit publishes, from the update as it will be committed
Announcer = Callable[[Committed], tuple[str, str]]

# KEYS: record, history, key reply. ARGV: the record as read, the new record, its TTL
# (ms), the history entry ("" for none), the history length, the key's reply ("" for no
# key), the key's window (ms), a channel and message to publish ("" for none). Returns 1
# (written), -1 (the record changed since it was read, or the key was applied meanwhile:
# re-read) or 0 (the session is gone).
COMMIT = """
local current = redis.call('GET', KEYS[1])
if not current then return 0 end
if current ~= ARGV[1] then return -1 end
if ARGV[6] ~= '' and redis.call('EXISTS', KEYS[3]) == 1 then return -1 end
redis.call('SET', KEYS[1], ARGV[2], 'PX', ARGV[3])
if ARGV[4] ~= '' then
  redis.call('RPUSH', KEYS[2], ARGV[4])
  redis.call('LTRIM', KEYS[2], -tonumber(ARGV[5]), -1)
  redis.call('PEXPIRE', KEYS[2], ARGV[3])
end
if ARGV[6] ~= '' then redis.call('SET', KEYS[3], ARGV[6], 'PX', ARGV[7]) end
if ARGV[8] ~= '' then redis.call('PUBLISH', ARGV[8], ARGV[9]) end
return 1
"""


LAST_WRITTEN_KEPT = 2048  # sessions whose last write a replica remembers (RedisSessionStore)
RECENT_KEYS = 16  # idempotency keys remembered with it (a re-send of one reads first)


def _never_sent(exc: BaseException) -> bool:
    """A connection error from connecting (refused, no such socket): the command never
    left this process, so it was not applied (Redis down, not a broken commit)."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, (ConnectionRefusedError, FileNotFoundError)):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


class RedisSessionStore:
    """Redis-backed store; a compare-and-set script makes updates safe across replicas.

    The store remembers the record it last wrote per session (``LAST_WRITTEN_KEPT``
    sessions): the next update of that session computes on it without reading, and the
    compare-and-set refuses it if anything wrote meanwhile (then it reads, as always).
    With a proxy that routes a session to one replica this saves a round trip per
    update; a session seen to be written elsewhere (a proxy spreading it) is read first
    from then on, so each such session wastes at most one computed update. A re-send of
    one of the session's last ``RECENT_KEYS`` keys reads first, so it is answered from the
    stored reply without computing; an older re-send may compute once before the script
    refuses it and the stored reply answers it (the change is pure: nothing is written).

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
        claim_lease_s: float = 10.0,
    ):
        import redis
        from redis.backoff import NoBackoff
        from redis.retry import Retry

        self._redis_mod = redis
        self.url = url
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
        self._lease_ms = max(1, int(claim_lease_s * 1000))
        # session id -> (the record's JSON as written, the record, the last keys applied
        # here); sessions written by another replica too (not remembered again)
        self._last: dict[str, tuple[str, SessionRecord, tuple[str, ...]]] = {}
        self._shared: set[str] = set()
        self._last_lock = threading.Lock()

    def _recall(self, session_id: str) -> tuple[str, SessionRecord, tuple[str, ...]] | None:
        """The record this replica last wrote for the session, taken out (a concurrent
        update of the session on this replica reads it from Redis)."""
        with self._last_lock:
            return self._last.pop(session_id, None)

    def _remember(
        self, session_id: str, raw: str, record: SessionRecord, keys: tuple[str, ...]
    ) -> None:
        with self._last_lock:
            if session_id in self._shared:
                return
            if len(self._last) >= LAST_WRITTEN_KEPT:
                self._last.pop(next(iter(self._last)))  # the longest unused
            self._last[session_id] = (raw, record, keys[-RECENT_KEYS:])

    def _written_elsewhere(self, session_id: str) -> None:
        with self._last_lock:
            if len(self._shared) >= LAST_WRITTEN_KEPT:
                self._shared.clear()
            self._shared.add(session_id)

    def _forget(self, session_id: str) -> None:
        with self._last_lock:
            self._last.pop(session_id, None)

    def _key(self, session_id: str) -> str:
        return f"{self.prefix}{session_id}"

    def _history_key(self, session_id: str) -> str:
        return f"{self._base}-history:{session_id}"

    def _idem_key(self, session_id: str, key: str) -> str:
        return f"{self._base}-idem:{session_id}:{key}"

    def _claim_key(self, session_id: str, key: str) -> str:
        return f"{self._base}-claim:{session_id}:{key}"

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
        self._forget(session_id)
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

    def begin(self, session_id: str, idem: Idempotency) -> Committed | Claim:
        """Before an expensive update (a frame's localization): the stored answer if the
        key was applied, else a claim on the key for ``claim_lease_s``; another request
        holding it is :class:`UpdateInProgress` (or 422 for another body). One round trip."""
        claim = Claim(session_id, idem.key, uuid.uuid4().hex, idem.digest)
        value = json.dumps({"token": claim.token, "digest": idem.digest})
        keys = (self._key(session_id), self._idem_key(session_id, idem.key),
                self._claim_key(session_id, idem.key))  # fmt: skip
        got = self._call(lambda: self.client.eval(BEGIN, len(keys), *keys, value, self._lease_ms))
        if got[0] == 0:
            raise UnknownSession(f"no session {session_id!r} (never created, deleted or expired)")
        if got[0] == 1:
            return replay_of(session_id, json.loads(got[1]), idem)
        if got[0] == 3:
            held = json.loads(got[1])
            if held["token"] != claim.token:  # (ours: a retried call whose reply was lost)
                raise held_by_another(session_id, idem, held["digest"], int(got[2]) / 1000)
        return claim

    def release(self, claim: Claim) -> None:
        """Give the key back (the update is committed or failed); the lease ends it anyway."""
        value = json.dumps({"token": claim.token, "digest": claim.digest})
        key = self._claim_key(claim.session_id, claim.key)
        try:
            self._call(lambda: self.client.eval(RELEASE, 1, key, value))
        except SessionStoreUnavailable:
            pass  # it expires with its lease

    def commit(
        self,
        session_id: str,
        fn: Changer,
        idem: Idempotency | None = None,
        announce: Announcer | None = None,
    ) -> Committed:
        """``fn``'s change, applied once; ``announce``: a message the commit publishes
        (the live feed's, when it shares this Redis) in the same script, so an update is
        announced exactly when it is written, without a round trip of its own."""
        key = self._key(session_id)
        ikey = None if idem is None else self._idem_key(session_id, idem.key)
        broken = 0  # connections lost so far (one is retried: a pooled one found dead)
        recalled = self._recall(session_id)  # what this replica wrote last, unread
        keys = () if recalled is None else recalled[2]
        if recalled is not None and idem is not None and idem.key in keys:
            recalled = None  # a re-send of a recent key: read its stored reply
        keys = (*keys, idem.key) if idem is not None else keys
        for _ in range(self.retries):
            new: SessionRecord | None = None  # set once the commit is under way
            change: Change | None = None
            try:
                if recalled is not None:
                    # the script checks it is still the stored record, and that the key
                    # was not applied meanwhile (a replay then reads, below)
                    raw: str | bytes = recalled[0]
                    old = recalled[1]
                else:
                    got, seen = self._read(key, ikey)
                    if got is None:
                        raise UnknownSession(f"no session {session_id!r}")
                    if seen is not None:
                        assert idem is not None
                        return replay_of(session_id, json.loads(seen), idem)
                    raw, old = got, SessionRecord.from_json(got)
                try:
                    change = fn(old)
                except Exception:
                    if recalled is None:
                        raise
                    # judged on the unread record: judge again on the stored one (a
                    # re-sent old fix is a replay there, not a conflict)
                    recalled = None
                    continue
                new = bump(old, change.record)
                done = Committed(session_id, new.revision, change.reply, record=new)
                text = new.to_json()
                written = self._write(raw, new, change, idem, announce and announce(done), text)
                if written == 1:
                    self._remember(session_id, text, new, keys)
                    return done
                if written == 0:
                    raise UnknownSession(f"no session {session_id!r}")
                if recalled is not None:  # another replica writes this session too
                    self._written_elsewhere(session_id)
                recalled = None
                continue  # another replica wrote first: re-read and re-apply (or replay)
            except self._redis_mod.RedisError as exc:
                lost: Exception = exc
            recalled = None  # after a broken connection: read what is stored
            if new is not None and change is not None and not _never_sent(lost):
                # did the commit land before it broke?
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

    def _read(self, key: str, ikey: str | None) -> tuple[bytes | None, bytes | None]:
        """The record and the key's stored reply, in one round trip (one ``MGET``: a
        pipeline object costs redis-py more than the command)."""
        if ikey is None:
            return self.client.get(key), None  # type: ignore[return-value]
        raw, seen = self.client.mget(key, ikey)
        return raw, seen  # type: ignore[return-value]

    def _write(
        self,
        raw: str | bytes,
        new: SessionRecord,
        change: Change,
        idem: Idempotency | None,
        message: tuple[str, str] | None = None,
        text: str | None = None,
    ) -> int:
        """The record (``text``: its JSON, if made already), its history entry and the
        key's reply, if the record is still ``raw``, and ``message`` published
        (:data:`COMMIT`'s answer)."""
        entry = stamped(change, new, idem)
        keep = entry is not None and self.history_length > 0
        reply = "" if idem is None else json_text(stored_reply(new, change, idem))
        ikey = self._key(new.id) if idem is None else self._idem_key(new.id, idem.key)
        keys = (self._key(new.id), self._history_key(new.id), ikey)
        args = (raw, new.to_json() if text is None else text, self.ttl_ms, json_text(entry) if keep else "",
                self.history_length, reply, self._window_ms, *(message or ("", "")))  # fmt: skip
        # EVAL, not EVALSHA: Redis caches the compiled script by its digest, and a
        # restarted Redis (which forgot it) needs no NOSCRIPT round trip
        return int(self.client.eval(COMMIT, len(keys), *keys, *args))

    def _landed(
        self, key: str, new: SessionRecord, change: Change, idem: Idempotency | None
    ) -> Committed | str:
        """After a commit whose reply was lost: the update as committed (the key holds
        our record, or the idempotency key's reply is stored: ours, or a replica's that
        applied the same key), "not_landed" (a revision at most ours that is not ours:
        the one we read, or a competing write that made our script refuse; or the key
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
