from __future__ import annotations

import json
import threading
import time
import uuid
from dataclasses import replace

import pytest

from app.domain.errors import SessionConflict, UnknownSession
from app.storage.sessions import (
    MemorySessionStore,
    RedisSessionStore,
    SessionRecord,
    make_session_store,
)


def _record(sid: str | None = None) -> SessionRecord:
    now = time.time()
    return SessionRecord(
        id=sid or uuid.uuid4().hex, vehicle_id="car-1", filter="spf", options={"a": 1},
        created_at=now, updated_at=now,
    )  # fmt: skip


@pytest.fixture(params=["memory", "redis"], ids=["memory", "redis"])
def store(request: pytest.FixtureRequest):
    if request.param == "memory":
        yield MemorySessionStore(ttl_seconds=60)
    else:
        server = request.getfixturevalue("redis_server")
        s = RedisSessionStore(server.url, ttl_seconds=60, prefix=f"t{uuid.uuid4().hex[:6]}:")
        yield s
        s.close()


def test_create_get_delete(store) -> None:
    r = _record()
    store.create(r)
    assert store.get(r.id) == r
    assert store.count() == 1
    with pytest.raises(SessionConflict):
        store.create(r)
    store.delete(r.id)
    with pytest.raises(UnknownSession):
        store.get(r.id)
    with pytest.raises(UnknownSession):
        store.delete(r.id)


def test_update_bumps_revision(store) -> None:
    r = _record()
    store.create(r)
    new = store.update(
        r.id, lambda old: replace(old, n_frames=old.n_frames + 1, last_timestamp=3.0)
    )
    assert new.revision == 1 and new.n_frames == 1
    assert store.get(r.id) == new


def test_failed_update_writes_nothing(store) -> None:
    r = _record()
    store.create(r)

    def refuse(old: SessionRecord) -> SessionRecord:
        raise SessionConflict("frame is older than the session's last")

    with pytest.raises(SessionConflict):
        store.update(r.id, refuse)
    assert store.get(r.id) == r


def test_update_unknown(store) -> None:
    with pytest.raises(UnknownSession):
        store.update("nope", lambda old: old)


def test_concurrent_updates_lose_nothing(store) -> None:
    r = _record()
    store.create(r)
    n_threads, n_each = 4, 25

    def work() -> None:
        for _ in range(n_each):
            store.update(r.id, lambda old: replace(old, n_frames=old.n_frames + 1))

    threads = [threading.Thread(target=work) for _ in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    final = store.get(r.id)
    assert final.n_frames == n_threads * n_each
    assert final.revision == n_threads * n_each


def test_memory_ttl_expiry() -> None:
    now = [0.0]
    s = MemorySessionStore(ttl_seconds=10, clock=lambda: now[0])
    r = _record()
    s.create(r)
    now[0] = 9.0
    s.update(r.id, lambda old: old)  # activity refreshes the TTL
    now[0] = 18.0
    assert s.get(r.id).id == r.id
    now[0] = 19.5
    with pytest.raises(UnknownSession, match="expired"):
        s.get(r.id)
    assert s.count() == 0


@pytest.mark.redis
def test_redis_replicas_share_sessions_and_survive_restart(redis_server) -> None:
    prefix = f"t{uuid.uuid4().hex[:6]}:"
    a = RedisSessionStore(redis_server.url, prefix=prefix)
    b = RedisSessionStore(redis_server.url, prefix=prefix)
    r = _record()
    a.create(r)
    b.update(r.id, lambda old: replace(old, n_frames=5))
    a.close()  # replica A goes away ...
    a2 = RedisSessionStore(redis_server.url, prefix=prefix)  # ... and comes back
    assert a2.get(r.id).n_frames == 5
    # cross-replica races: two stores, interleaved updates, none lost
    threads = [
        threading.Thread(
            target=lambda s=s: [
                s.update(r.id, lambda o: replace(o, n_frames=o.n_frames + 1)) for _ in range(20)
            ]
        )
        for s in (a2, b)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert b.get(r.id).n_frames == 45


@pytest.mark.redis
def test_redis_ttl(redis_server) -> None:
    s = RedisSessionStore(redis_server.url, ttl_seconds=0.3, prefix=f"t{uuid.uuid4().hex[:6]}:")
    r = _record()
    s.create(r)
    time.sleep(0.6)
    with pytest.raises(UnknownSession):
        s.get(r.id)


def test_record_from_newer_format_is_refused() -> None:
    r = replace(_record(), format_version=99)
    with pytest.raises(SessionConflict, match="newer credloc"):
        SessionRecord.from_json(r.to_json())


def test_store_spec() -> None:
    assert isinstance(make_session_store("memory", 5), MemorySessionStore)
    with pytest.raises(ValueError, match="memory' or a redis"):
        make_session_store("postgres://x", 5)


def test_record_from_before_the_start_anchor_loads_with_the_heading_known() -> None:
    d = json.loads(_record().to_json())
    del d["start_anchor"]
    d["format_version"] = 1
    back = SessionRecord.from_json(json.dumps(d))
    assert back.start_anchor is None and back.format_version == 1


def _kill(server) -> None:
    """SIGKILL: Redis dies without a goodbye (no final AOF rewrite, no client goodbyes)."""
    server.proc.kill()
    server.proc.wait(10)
    server.proc = None


@pytest.mark.redis
def test_redis_down_gives_unavailable_and_a_restart_continues_the_session(
    redis_server, tmp_path
) -> None:
    """Every call raised redis.ConnectionError (a 500 at the API); now each raises
    SessionStoreUnavailable saying nothing was changed, and after a restart on the same
    port and data (append-only file) the session goes on from its last revision."""
    from app.storage.sessions import SessionStoreUnavailable
    from tests.conftest import RedisServer

    server = RedisServer(tmp_path)
    server.start()
    s = RedisSessionStore(server.url, ttl_seconds=60)
    try:
        r = _record()
        s.create(r)
        for _ in range(2):
            s.update(r.id, lambda old: replace(old, n_frames=old.n_frames + 1))
        _kill(server)
        calls = {
            "get": lambda: s.get(r.id),
            "update": lambda: s.update(r.id, lambda old: replace(old, n_frames=99)),
            "create": lambda: s.create(_record()),
            "delete": lambda: s.delete(r.id),
            "count": s.count,
        }
        for name, call in calls.items():
            with pytest.raises(SessionStoreUnavailable) as err:
                call()
            assert err.value.detail["outcome"] == "not_applied", name
        assert s.ping() is False
        server.start()  # same port, same directory: the append-only file is replayed
        assert s.ping() is True
        back = s.get(r.id)
        assert (back.revision, back.n_frames) == (2, 2)  # the refused update never landed
        after = s.update(r.id, lambda old: replace(old, n_frames=old.n_frames + 1))
        assert (after.revision, after.n_frames) == (3, 3)
        assert s.count() == 1
    finally:
        s.close()
        server.stop()


@pytest.mark.redis
def test_a_connection_broken_during_an_update_applies_it_once(redis_server) -> None:
    """The store's connection is killed (CLIENT KILL, by another client) between the
    read and the commit: the store checks the commit did not land, retries on a new
    connection and applies the update once."""
    import redis

    s = RedisSessionStore(redis_server.url, prefix=f"t{uuid.uuid4().hex[:6]}:")
    admin = redis.Redis.from_url(redis_server.url)
    r = _record()
    s.create(r)
    calls = [0]

    def bump_once_killing_the_first_connection(old: SessionRecord) -> SessionRecord:
        calls[0] += 1
        if calls[0] == 1:
            admin.client_kill_filter(_type="normal", skipme=True)
        return replace(old, n_frames=old.n_frames + 1)

    try:
        new = s.update(r.id, bump_once_killing_the_first_connection)
        assert calls[0] == 2
        assert (new.revision, new.n_frames) == (1, 1)
        assert s.get(r.id) == new
    finally:
        s.close()
        admin.close()


def test_a_broken_commit_under_a_later_write_is_reported_unknown_not_reapplied(
    redis_server,
) -> None:
    """The store's connection is killed during its commit while two later writes (by
    another replica) land on the key: whether ours is under them cannot be told from
    the key, so the store answers "unknown" (503) instead of applying the update again."""
    import redis

    from app.storage.sessions import SessionStoreUnavailable

    s = RedisSessionStore(redis_server.url, prefix=f"t{uuid.uuid4().hex[:6]}:")
    admin = redis.Redis.from_url(redis_server.url)
    r = _record()
    s.create(r)
    later = replace(r, revision=2, n_frames=7)
    calls = [0]

    def bump_while_others_write(old: SessionRecord) -> SessionRecord:
        calls[0] += 1
        admin.set(s._key(r.id), later.to_json())
        admin.client_kill_filter(_type="normal", skipme=True)
        return replace(old, n_frames=old.n_frames + 1)

    try:
        with pytest.raises(SessionStoreUnavailable) as err:
            s.update(r.id, bump_while_others_write)
        assert calls[0] == 1
        assert err.value.detail["outcome"] == "unknown"
        assert err.value.detail["revision_if_applied"] == 1
        assert s.get(r.id) == later  # the other replica's write, nothing re-applied on it
    finally:
        s.close()
        admin.close()
