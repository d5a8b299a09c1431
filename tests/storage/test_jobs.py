"""Job stores: records any replica reads, one lease per map (memory and a real Redis)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from app.services.rebuild import JobManager, _judged
from app.storage.jobs import MemoryJobStore, RedisJobStore
from tests.conftest import RedisServer


@pytest.fixture(params=["memory", "redis"])
def stores(request: pytest.FixtureRequest) -> Iterator[tuple]:
    """Two handles on one store (as two replicas hold them)."""
    if request.param == "memory":
        store = MemoryJobStore()
        yield store, store
        return
    server: RedisServer = request.getfixturevalue("redis_server")
    a, b = RedisJobStore(server.url, prefix="t-jobs:"), RedisJobStore(server.url, prefix="t-jobs:")
    a.client.flushdb()
    yield a, b
    a.close()
    b.close()


def _job(job_id: str, created: float, state: str = "running") -> dict:
    return {"id": job_id, "kind": "error-models", "state": state, "created_at": created,
            "heartbeat_at": created, "progress": {}}  # fmt: skip


def test_records_are_read_by_every_handle_newest_first(stores: tuple) -> None:
    a, b = stores
    a.put(_job("aaaaaaaaaaaa", 1.0, "succeeded"))
    b.put(_job("bbbbbbbbbbbb", 2.0))
    assert b.get("aaaaaaaaaaaa")["state"] == "succeeded" and a.get("nope") is None
    assert [j["id"] for j in a.list()] == ["bbbbbbbbbbbb", "aaaaaaaaaaaa"]
    a.put({**_job("aaaaaaaaaaaa", 1.0), "progress": {"done": 3}})  # an update replaces
    assert b.get("aaaaaaaaaaaa")["progress"] == {"done": 3}


def test_one_lease_per_map_renewed_and_released_by_its_holder_only(stores: tuple) -> None:
    a, b = stores
    assert a.claim("map1", "job-a", 5.0) is None
    assert b.claim("map1", "job-b", 5.0) == "job-a"  # the other replica is refused
    assert b.claim("map2", "job-b", 5.0) is None  # another map is free
    assert not b.renew("map1", "job-b", 5.0) and a.renew("map1", "job-a", 5.0)
    b.release("map1", "job-b")  # not the holder: no effect
    assert a.holder("map1") == "job-a"
    a.release("map1", "job-a")
    assert b.claim("map1", "job-b", 0.2) is None
    time.sleep(0.4)  # a holder that stopped renewing: the lease expires
    assert a.holder("map1") is None and a.claim("map1", "job-a", 5.0) is None


def test_a_running_record_nobody_renews_reads_as_lost() -> None:
    stale = _job("cccccccccccc", time.time() - 120)
    judged = _judged(stale, ttl_s=30.0)
    assert judged["state"] == "failed" and judged["error"].startswith("lost")
    fresh = _job("dddddddddddd", time.time())
    assert _judged(fresh, ttl_s=30.0)["state"] == "running"
    done = _job("eeeeeeeeeeee", time.time() - 120, "succeeded")
    assert _judged(done, ttl_s=30.0)["state"] == "succeeded"


def test_a_second_job_is_refused_while_the_first_holds_the_map(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import sys

    from app.services.rebuild import JobBusy

    store = MemoryJobStore()
    slow = [
        sys.executable,
        "-c",
        "import time, json; time.sleep(2); print(json.dumps({'event': 'done', 'version': 'v1'}))",
    ]  # noqa: E501
    served: list[dict] = []
    one = JobManager(store, "m", lambda kind, params: slow, lambda r: served.append(r) or True)
    two = JobManager(store, "m", lambda kind, params: slow, lambda r: True)  # another replica
    job = one.start("error-models")
    with pytest.raises(JobBusy) as busy:
        two.start("error-models")
    assert busy.value.job["id"] == job.id
    finished = two.wait(job.id, 30)  # read through the other manager
    assert finished is not None and finished["state"] == "succeeded"
    assert finished["result"] == {"version": "v1", "served_here": True} and served
    assert two.start("error-models").id != job.id  # the lease was released
