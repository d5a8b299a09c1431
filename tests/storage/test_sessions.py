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
