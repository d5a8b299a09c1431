"""Background-job records (rebuilds, map changes) where every replica can read them.

A job record is a small JSON object (``app/services/rebuild.py`` writes it: state,
progress, result, error). The store also holds one **lease** per map: the job that
may change the map now. A replica claims it before starting a job and renews it while
the job runs; a second request, on any replica, finds it taken (409). A lease whose
holder died expires after its TTL, so a killed replica never blocks the map for good,
and a record whose lease expired while it said ``running`` is reported as failed.

* :class:`MemoryJobStore`: one process (the ``memory`` session store's replica);
* :class:`RedisJobStore`: keys ``credloc:job:<id>`` (JSON, kept
  :data:`RETENTION_S`), ``credloc:jobs`` (sorted set of ids by creation time) and
  ``credloc:job-lease:<map>`` (the holder's job id, ``SET NX PX``; renewed and
  released only by its holder, with a compare-and-set script).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Protocol

RETENTION_S = 7 * 24 * 3600
MAX_LISTED = 200


class JobStoreUnavailable(Exception):
    """The shared store cannot be reached (the message says which)."""


class JobStore(Protocol):
    def put(self, job: dict[str, Any]) -> None: ...
    def get(self, job_id: str) -> dict[str, Any] | None: ...
    def list(self, limit: int = 50) -> list[dict[str, Any]]: ...
    def claim(self, scope: str, job_id: str, ttl_s: float) -> str | None: ...
    def renew(self, scope: str, job_id: str, ttl_s: float) -> bool: ...
    def release(self, scope: str, job_id: str) -> None: ...
    def holder(self, scope: str) -> str | None: ...
    def close(self) -> None: ...


class MemoryJobStore:
    """Jobs and leases in this process."""

    def __init__(self) -> None:
        self._jobs: dict[str, dict[str, Any]] = {}
        self._leases: dict[str, tuple[str, float]] = {}
        self._lock = threading.Lock()

    def put(self, job: dict[str, Any]) -> None:
        with self._lock:
            self._jobs[job["id"]] = json.loads(json.dumps(job))  # a copy, as Redis would hold

    def get(self, job_id: str) -> dict[str, Any] | None:
        with self._lock:
            job = self._jobs.get(job_id)
            return None if job is None else json.loads(json.dumps(job))

    def list(self, limit: int = 50) -> list[dict[str, Any]]:
        with self._lock:
            jobs = sorted(self._jobs.values(), key=lambda j: j["created_at"], reverse=True)
            return [json.loads(json.dumps(j)) for j in jobs[:limit]]

    def claim(self, scope: str, job_id: str, ttl_s: float) -> str | None:
        with self._lock:
            held = self._leases.get(scope)
            if held is not None and held[1] > time.monotonic() and held[0] != job_id:
                return held[0]
            self._leases[scope] = (job_id, time.monotonic() + ttl_s)
            return None

    def renew(self, scope: str, job_id: str, ttl_s: float) -> bool:
        with self._lock:
            held = self._leases.get(scope)
            if held is None or held[0] != job_id:
                return False
            self._leases[scope] = (job_id, time.monotonic() + ttl_s)
            return True

    def release(self, scope: str, job_id: str) -> None:
        with self._lock:
            if self._leases.get(scope, ("", 0.0))[0] == job_id:
                del self._leases[scope]

    def holder(self, scope: str) -> str | None:
        with self._lock:
            held = self._leases.get(scope)
            return held[0] if held is not None and held[1] > time.monotonic() else None

    def close(self) -> None:
        pass


_RENEW = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('pexpire', KEYS[1], ARGV[2]) else return 0 end"  # noqa: E501
_RELEASE = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) else return 0 end"  # noqa: E501


class RedisJobStore:
    """Jobs and leases in Redis, shared by every replica that uses it."""

    def __init__(self, url: str, prefix: str = "credloc:", timeout_s: float = 2.0) -> None:
        import redis
        from redis.backoff import NoBackoff
        from redis.retry import Retry

        self._errors = (redis.ConnectionError, redis.TimeoutError)
        self.client = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
            retry=Retry(NoBackoff(), 0),
        )  # fmt: skip
        self.prefix = prefix

    def _call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except self._errors as exc:
            raise JobStoreUnavailable(f"job store (Redis) unavailable: {exc}") from exc

    def put(self, job: dict[str, Any]) -> None:
        key = f"{self.prefix}job:{job['id']}"
        pipe = self.client.pipeline(transaction=True)
        pipe.set(key, json.dumps(job), ex=RETENTION_S)
        pipe.zadd(f"{self.prefix}jobs", {job["id"]: float(job["created_at"])})
        pipe.zremrangebyrank(f"{self.prefix}jobs", 0, -MAX_LISTED - 1)
        self._call(pipe.execute)

    def get(self, job_id: str) -> dict[str, Any] | None:
        raw = self._call(self.client.get, f"{self.prefix}job:{job_id}")
        return None if raw is None else dict(json.loads(raw))

    def list(self, limit: int = 50) -> list[dict[str, Any]]:
        ids = self._call(self.client.zrevrange, f"{self.prefix}jobs", 0, max(0, limit - 1))
        if not ids:
            return []
        raws = self._call(self.client.mget, [f"{self.prefix}job:{i.decode()}" for i in ids])
        return [dict(json.loads(r)) for r in raws if r is not None]

    def _lease(self, scope: str) -> str:
        return f"{self.prefix}job-lease:{scope}"

    def claim(self, scope: str, job_id: str, ttl_s: float) -> str | None:
        ok = self._call(self.client.set, self._lease(scope), job_id, nx=True, px=int(ttl_s * 1000))
        if ok:
            return None
        held = self._call(self.client.get, self._lease(scope))
        if held is None:  # expired between the two calls: try once more
            ok = self._call(
                self.client.set, self._lease(scope), job_id, nx=True, px=int(ttl_s * 1000)
            )
            return None if ok else "unknown"
        return str(held.decode())

    def renew(self, scope: str, job_id: str, ttl_s: float) -> bool:
        return bool(
            self._call(self.client.eval, _RENEW, 1, self._lease(scope), job_id, int(ttl_s * 1000))
        )

    def release(self, scope: str, job_id: str) -> None:
        self._call(self.client.eval, _RELEASE, 1, self._lease(scope), job_id)

    def holder(self, scope: str) -> str | None:
        held = self._call(self.client.get, self._lease(scope))
        return None if held is None else str(held.decode())

    def close(self) -> None:
        self.client.close()


def make_job_store(spec: str) -> MemoryJobStore | RedisJobStore:
    """The job store beside the session store: ``memory`` or the same Redis URL."""
    if spec == "memory":
        return MemoryJobStore()
    return RedisJobStore(spec)
