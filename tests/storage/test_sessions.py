from __future__ import annotations

import json
import math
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


def test_updates_of_a_non_ascii_record_compare_as_written(store) -> None:
    """The record is written as UTF-8 (not ASCII escapes): the compare-and-set on the
    record this replica wrote last still matches the stored bytes, update after update."""
    r = replace(_record(), vehicle_id="vélo-ü-車")
    store.create(r)
    for _ in range(3):
        store.update(r.id, lambda old: replace(old, n_frames=old.n_frames + 1))
    got = store.get(r.id)
    assert (got.revision, got.n_frames, got.vehicle_id) == (3, 3, "vélo-ü-車")
    # Redis: no compare-and-set refused the remembered record (it would mark it shared)
    assert r.id not in getattr(store, "_shared", set())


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


def test_record_json_gives_back_the_same_values() -> None:
    """The record's JSON (pydantic_core's encoder) reads back as written: floats to the
    last bit, NaN and infinities, non-ASCII text, and a lone surrogate (which that
    encoder refuses) through json.dumps."""
    floats = [0.1, 1 / 3, -0.0, 1e-9, 1e16, 2.5e-310, 1.7976931348623157e308, 123456789.123]
    odd = [math.nan, math.inf, -math.inf]
    for vehicle in ("car-1", "vélo-ü", "bad-\ud800"):
        r = replace(
            _record(), vehicle_id=vehicle, state={"cov": floats, "odd": odd, "n": [1, None]}
        )
        back = SessionRecord.from_json(r.to_json())
        assert back.vehicle_id == vehicle
        assert (
            back.state is not None and back.state["cov"] == floats and back.state["n"] == [1, None]
        )
        assert [repr(v) for v in back.state["odd"]] == ["nan", "inf", "-inf"]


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

    server = RedisServer(tmp_path, appendfsync="always")  # SIGKILL right after the writes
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
    read and the commit: the update is applied once. Either the pool finds the pooled
    connection dead when the commit takes it (redis-py checks it on checkout) and commits
    on a new one, or the commit meets the dead connection and the store checks that it
    did not land, reads again and applies it on a new connection (the change runs twice,
    the update lands once)."""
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
        assert calls[0] in (1, 2)
        assert (new.revision, new.n_frames) == (1, 1)
        assert s.get(r.id) == new
    finally:
        s.close()
        admin.close()


def test_a_broken_commit_under_a_later_write_is_reported_unknown_not_reapplied(
    redis_server, cutter
) -> None:
    """The store's commit runs but its reply is lost (the proxy cuts the connection) while
    a later write (by another replica) lands on the key: whether ours is under it cannot
    be told from the key, so the store answers "unknown" (503) instead of applying the
    update again."""
    import redis

    from app.storage.sessions import SessionStoreUnavailable

    prefix = f"t{uuid.uuid4().hex[:6]}:"
    s = RedisSessionStore(cutter.url, prefix=prefix)
    admin = redis.Redis.from_url(redis_server.url)
    r = _record()
    s.create(r)
    later = replace(r, revision=2, n_frames=7)
    calls = [0]

    def bump(old: SessionRecord) -> SessionRecord:
        calls[0] += 1
        return replace(old, n_frames=old.n_frames + 1)

    try:
        cutter.cut_after_exec(then=lambda: admin.set(s._key(r.id), later.to_json()))
        with pytest.raises(SessionStoreUnavailable) as err:
            s.update(r.id, bump)
        assert calls[0] == 1 and cutter.cuts == 1
        assert err.value.detail["outcome"] == "unknown"
        assert err.value.detail["revision_if_applied"] == 1
        assert s.get(r.id) == later  # the other replica's write, nothing re-applied on it
    finally:
        s.close()
        admin.close()


# -- idempotency keys and history -------------------------------------------------------


def _bump_change(calls: list[int] | None = None):
    from app.storage.sessions import Change

    def change(old: SessionRecord) -> Change:
        if calls is not None:
            calls.append(old.revision)
        new = replace(old, n_frames=old.n_frames + 1)
        return Change(new, {"n": new.n_frames}, {"kind": "fix", "timestamp": float(new.n_frames)})

    return change


@pytest.fixture(params=["memory", "redis"], ids=["memory", "redis"])
def small_store(request: pytest.FixtureRequest):
    """A store keeping 3 history entries and keys for 0.4 s."""
    kept = {"history_length": 3, "idempotency_window_s": 0.4}
    if request.param == "memory":
        yield MemorySessionStore(ttl_seconds=60, **kept)
    else:
        server = request.getfixturevalue("redis_server")
        prefix = f"t{uuid.uuid4().hex[:6]}:"
        s = RedisSessionStore(server.url, ttl_seconds=60, prefix=prefix, **kept)
        yield s
        s.close()


def test_a_resent_key_is_answered_from_the_store_and_changes_nothing(small_store) -> None:
    from app.storage.sessions import Idempotency, IdempotencyKeyReused

    r = _record()
    small_store.create(r)
    calls: list[int] = []
    first = small_store.commit(r.id, _bump_change(calls), Idempotency("k1", "d1"))
    again = small_store.commit(r.id, _bump_change(calls), Idempotency("k1", "d1"))
    assert (first.revision, first.replayed, again.revision, again.replayed) == (1, False, 1, True)
    assert again.reply == first.reply == {"n": 1} and calls == [0]
    assert small_store.replay(r.id, Idempotency("k1", "d1")).revision == 1
    assert small_store.replay(r.id, Idempotency("k2", "d1")) is None
    with pytest.raises(IdempotencyKeyReused, match="different request"):
        small_store.commit(r.id, _bump_change(calls), Idempotency("k1", "other body"))
    other = small_store.commit(r.id, _bump_change(calls), Idempotency("k2", "d2"))
    assert other.revision == 2 and small_store.get(r.id).revision == 2
    time.sleep(0.5)  # past the window: the key is forgotten and applies again
    late = small_store.commit(r.id, _bump_change(calls), Idempotency("k1", "d1"))
    assert (late.revision, late.replayed) == (3, False)


def test_history_keeps_the_last_entries_with_revision_and_key(small_store) -> None:
    from app.storage.sessions import Idempotency

    r = _record()
    small_store.create(r)
    assert small_store.history(r.id).entries == []
    for k in range(5):
        small_store.commit(r.id, _bump_change(), Idempotency(f"k{k}", "d") if k % 2 else None)
    h = small_store.history(r.id)
    assert (h.revision, h.capacity, h.more) == (5, 3, False)
    assert [e["revision"] for e in h.entries] == [3, 4, 5]
    assert [e["idempotency_key"] for e in h.entries] == [None, "k3", None]
    assert [e["timestamp"] for e in h.entries] == [3.0, 4.0, 5.0]
    assert all(e["committed_at"] >= r.created_at for e in h.entries)
    assert [e["revision"] for e in small_store.history(r.id, after=3).entries] == [4, 5]
    page = small_store.history(r.id, after=2, limit=2)
    assert [e["revision"] for e in page.entries] == [3, 4] and page.more
    assert small_store.history(r.id, after=5).entries == []
    small_store.update(r.id, lambda old: old)  # a bare record leaves no entry
    assert [e["revision"] for e in small_store.history(r.id).entries] == [3, 4, 5]
    small_store.delete(r.id)
    with pytest.raises(UnknownSession):
        small_store.history(r.id)
    with pytest.raises(UnknownSession):
        small_store.replay(r.id, Idempotency("k1", "d"))


@pytest.mark.redis
def test_two_stores_applying_one_key_at_once_commit_it_once(redis_server) -> None:
    """Replicas A and B get the same key at the same moment (8 rounds of 2 x 4 threads):
    each round commits once and every answer carries that commit's revision."""
    from app.storage.sessions import Idempotency
    from tests.faults import at_once

    prefix = f"t{uuid.uuid4().hex[:6]}:"
    stores = [RedisSessionStore(redis_server.url, prefix=prefix) for _ in range(2)]
    r = _record()
    stores[0].create(r)
    try:
        for round_ in range(8):
            idem = Idempotency(f"key-{round_}", "digest")
            answers = at_once(8, lambda j, i=idem: stores[j % 2].commit(r.id, _bump_change(), i))
            assert [a.revision for a in answers] == [round_ + 1] * 8
            assert sum(not a.replayed for a in answers) == 1
        h = stores[1].history(r.id)
        assert [e["idempotency_key"] for e in h.entries] == [f"key-{k}" for k in range(8)]
        assert stores[0].get(r.id).n_frames == 8
    finally:
        for s in stores:
            s.close()


@pytest.fixture
def cutter(redis_server):
    from tests.faults import RedisCutter

    c = RedisCutter(redis_server.port)
    yield c
    c.close()


@pytest.mark.redis
@pytest.mark.parametrize("where", ["after_exec", "before_exec"], ids=["landed", "not-landed"])
def test_a_keyed_commit_whose_connection_is_cut_applies_once(redis_server, cutter, where) -> None:
    """The connection to Redis is cut (a real TCP close by a proxy) right after the commit (EXEC or EVAL)
    reached Redis (it ran; the reply is lost) or just before (it never ran): the store
    asks the key's stored reply and answers the commit once, without a 503."""
    from app.storage.sessions import Idempotency

    prefix = f"t{uuid.uuid4().hex[:6]}:"
    s = RedisSessionStore(cutter.url, prefix=prefix)
    other = RedisSessionStore(redis_server.url, prefix=prefix)
    r = _record()
    s.create(r)
    try:
        getattr(cutter, f"cut_{where}")()
        done = s.commit(r.id, _bump_change(), Idempotency("k", "d"))
        assert cutter.cuts == 1 and (done.revision, done.replayed) == (1, False)
        again = other.commit(r.id, _bump_change(), Idempotency("k", "d"))
        assert (again.revision, again.replayed) == (1, True)
        assert [e["revision"] for e in other.history(r.id).entries] == [1]
        assert other.get(r.id).n_frames == 1
    finally:
        s.close()
        other.close()


@pytest.mark.redis
def test_a_cut_commit_that_cannot_be_checked_is_unknown_and_a_resend_applies_once(
    redis_server, cutter
) -> None:
    """The commit ran, its reply was lost and Redis cannot be reached to ask: 503 with
    outcome unknown. The client re-sends with the same key to the other replica and gets
    the first commit's revision; nothing is applied twice."""
    from app.storage.sessions import Idempotency, SessionStoreUnavailable

    prefix = f"t{uuid.uuid4().hex[:6]}:"
    s = RedisSessionStore(cutter.url, prefix=prefix)
    other = RedisSessionStore(redis_server.url, prefix=prefix)
    r = _record()
    s.create(r)
    try:
        cutter.cut_after_exec()
        cutter.refuse(1.5)
        with pytest.raises(SessionStoreUnavailable) as err:
            s.commit(r.id, _bump_change(), Idempotency("k", "d"))
        assert err.value.detail["outcome"] == "unknown"
        assert "same Idempotency-Key" in err.value.message
        again = other.commit(r.id, _bump_change(), Idempotency("k", "d"))
        assert (again.revision, again.replayed) == (1, True)
        time.sleep(1.6)
        assert s.commit(r.id, _bump_change(), Idempotency("k", "d")).replayed
        assert other.get(r.id).n_frames == 1 and len(other.history(r.id).entries) == 1
    finally:
        s.close()
        other.close()


def test_a_claimed_key_is_in_progress_until_released_or_its_lease_ends(redis_server) -> None:
    """``begin`` claims a key for the request processing it (a frame being localized):
    a second ``begin`` (any replica) is UpdateInProgress, or 422 for another body; after
    ``release`` the key can be claimed again, after the commit ``begin`` is the replay,
    and a holder that never releases (a dead replica) holds it for the lease only."""
    from app.storage.sessions import (
        Claim,
        Idempotency,
        IdempotencyKeyReused,
        UpdateInProgress,
    )

    prefix = f"t{uuid.uuid4().hex[:6]}:"
    stores = [RedisSessionStore(redis_server.url, prefix=prefix, claim_lease_s=0.5)
              for _ in range(2)]  # fmt: skip
    memory = MemorySessionStore(claim_lease_s=0.5)
    try:
        for a, b in ((stores[0], stores[1]), (memory, memory)):
            r = _record()
            a.create(r)
            claim = a.begin(r.id, Idempotency("k", "d"))
            assert isinstance(claim, Claim)
            with pytest.raises(UpdateInProgress) as busy:
                b.begin(r.id, Idempotency("k", "d"))
            assert busy.value.retry_after_s == 1
            assert 0 < busy.value.detail["lease_remaining_s"] <= 0.5
            with pytest.raises(IdempotencyKeyReused):
                b.begin(r.id, Idempotency("k", "other body"))
            a.release(claim)
            again = b.begin(r.id, Idempotency("k", "d"))
            assert isinstance(again, Claim)
            b.commit(r.id, _bump_change(), Idempotency("k", "d"))
            b.release(again)
            replay = a.begin(r.id, Idempotency("k", "d"))
            assert replay.replayed and replay.revision == 1  # type: ignore[union-attr]
            assert isinstance(a.begin(r.id, Idempotency("dead", "d")), Claim)  # never released
            time.sleep(0.7)
            assert isinstance(b.begin(r.id, Idempotency("dead", "d")), Claim)
            with pytest.raises(UnknownSession):
                a.begin("nope", Idempotency("k", "d"))
    finally:
        for s in stores:
            s.close()


@pytest.mark.redis
def test_a_replica_updates_its_last_write_unread_and_reads_after_a_write_elsewhere(
    redis_server,
) -> None:
    """A store computes the next update on the record it wrote last (no read) and the
    compare-and-set guards it: a write by another replica in between makes it re-read
    and re-apply on that one, and that session is read first from then on."""
    from app.storage.sessions import Idempotency

    prefix = f"t{uuid.uuid4().hex[:6]}:"
    a, b = (RedisSessionStore(redis_server.url, prefix=prefix) for _ in range(2))
    reads: list[str] = []
    read = a._read
    a._read = lambda key, ikey: reads.append(key) or read(key, ikey)  # type: ignore[method-assign]
    r = _record()
    a.create(r)
    try:
        calls: list[int] = []
        assert a.commit(r.id, _bump_change(calls), Idempotency("k1", "d")).revision == 1
        assert a.commit(r.id, _bump_change(calls), Idempotency("k2", "d")).revision == 2
        assert len(reads) == 1 and calls == [0, 1]  # the second computed on its own write
        assert b.commit(r.id, _bump_change(), Idempotency("k3", "d")).revision == 3
        done = a.commit(r.id, _bump_change(calls), Idempotency("k4", "d"))
        # computed on revision 2 (refused), then on B's revision 3 as read
        assert (done.revision, done.reply, calls[2:]) == (4, {"n": 4}, [2, 3])
        assert a.get(r.id).n_frames == 4 and len(reads) == 2
        assert a.commit(r.id, _bump_change(calls), Idempotency("k5", "d")).revision == 5
        assert len(reads) == 3  # written elsewhere once: read first from then on
        assert [e["idempotency_key"] for e in b.history(r.id).entries] == [
            "k1", "k2", "k3", "k4", "k5"]  # fmt: skip
    finally:
        a.close()
        b.close()


@pytest.mark.redis
def test_a_resent_old_key_on_a_remembered_record_is_a_replay_not_a_conflict(
    redis_server,
) -> None:
    """A re-send older than the keys remembered with the record is computed on that
    record, where it fails (its timestamp is past); judged again on the stored record
    it is the stored reply, and a re-sent recent key is answered without computing."""
    from app.storage.redis_sessions import RECENT_KEYS
    from app.storage.sessions import Change, Idempotency

    s = RedisSessionStore(redis_server.url, prefix=f"t{uuid.uuid4().hex[:6]}:")
    r = _record()
    s.create(r)
    calls: list[int] = []

    def fix_at(t: int):
        def change(old: SessionRecord) -> Change:
            calls.append(old.revision)
            if old.n_frames >= t:
                raise SessionConflict(f"timestamp {t} is older than the session's last")
            new = replace(old, n_frames=t)
            return Change(new, {"t": t}, {"kind": "fix", "timestamp": float(t)})

        return change

    try:
        n = RECENT_KEYS + 3
        for t in range(1, n + 1):
            assert s.commit(r.id, fix_at(t), Idempotency(f"k{t}", f"d{t}")).revision == t
        first = s.commit(r.id, fix_at(1), Idempotency("k1", "d1"))
        assert (first.revision, first.reply, first.replayed) == (1, {"t": 1}, True)
        before = len(calls)
        last = s.commit(r.id, fix_at(n), Idempotency(f"k{n}", f"d{n}"))
        assert (last.revision, last.replayed, len(calls)) == (n, True, before)
        assert s.get(r.id).revision == n
    finally:
        s.close()
