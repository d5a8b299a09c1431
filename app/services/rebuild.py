"""Background map jobs (error-model rebuilds, adding and retiring traversals).

A job runs the matching ``credloc`` command as a child process: it uses its own
core(s) (its batch work goes to the Dask cluster when one is configured), cannot
crash the server, and publishes through the error-model store, which stages,
validates and only then moves ``CURRENT``. The child reports progress as JSON lines
on stdout; this module turns them into the job record, kept in the shared job store
(``app/storage/jobs.py``) so that every replica answers ``GET /v1/admin/jobs/{id}``.

One job per map at a time, across replicas: a job holds the map's lease in the job
store (claimed before it starts, renewed every :attr:`JobManager.heartbeat_s` while
it runs, released when it ends), and the child additionally holds the store's file
lock. A child that fails or is killed leaves ``CURRENT`` (and so what every replica
serves) as it was; the child dies with the replica that started it, and a job whose
replica stopped renewing its lease reads as ``failed`` once the lease has expired.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.storage.jobs import JobStore

log = logging.getLogger("credloc.rebuild")

JOB_KINDS = ("error-models", "add-traversal", "retire-traversal")
ACTIVE = ("queued", "running")


@dataclass
class Job:
    id: str
    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    state: str = "queued"  # queued | running | succeeded | failed
    replica: str = ""
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    heartbeat_at: float | None = None
    progress: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] | None = None
    error: str | None = None
    log_tail: deque[str] = field(default_factory=lambda: deque(maxlen=40))
    pid: int | None = None
    saved_at: float = field(default=0.0, repr=False)  # monotonic, for throttled saves

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "params": self.params,
            "state": self.state,
            "replica": self.replica,
            "created_at": self.created_at,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "heartbeat_at": self.heartbeat_at,
            "progress": self.progress,
            "result": self.result,
            "error": self.error,
            "log_tail": list(self.log_tail)[-10:],
            "pid": self.pid,
        }


class JobBusy(Exception):
    """Another job holds the map (``job`` is its record, as stored)."""

    def __init__(self, job: dict[str, Any]) -> None:
        super().__init__(f"job {job.get('id')} ({job.get('kind')}) is still {job.get('state')}")
        self.job = job


Command = Callable[[str, dict[str, Any]], Sequence[str]]  # (kind, params) -> argv


class JobManager:
    """Starts jobs on this replica and reads every replica's from the shared store.

    ``on_success(result)`` makes this replica serve the published version and
    returns False when it does not (pinned to a version); the job's result says so
    in ``served_here``.
    """

    lease_ttl_s = 30.0
    heartbeat_s = 2.0

    def __init__(
        self,
        store: JobStore,
        scope: str,
        command: Command,
        on_success: Callable[[dict[str, Any]], bool | None],
    ) -> None:
        self.store = store
        self.scope = scope
        self._command = command
        self._on_success = on_success
        self.replica = f"{socket.gethostname()}:{os.getpid()}"
        self._local: dict[str, Job] = {}
        self._procs: dict[str, subprocess.Popen[str]] = {}
        self._lock = threading.Lock()

    def start(self, kind: str, params: dict[str, Any] | None = None) -> Job:
        """Claim the map's lease and start a job; :class:`JobBusy` when one holds it."""
        if kind not in JOB_KINDS:
            raise ValueError(f"job kind must be one of {JOB_KINDS}, got {kind!r}")
        job = Job(id=uuid.uuid4().hex[:12], kind=kind, params=dict(params or {}),
                  replica=self.replica)  # fmt: skip
        with self._lock:
            holder = self.store.claim(self.scope, job.id, self.lease_ttl_s)
            if holder is not None:
                raise JobBusy(self.get(holder) or {"id": holder, "state": "running"})
            job.heartbeat_at = time.time()
            self._local[job.id] = job
            self.store.put(job.to_dict())
        threading.Thread(target=self._run, args=(job,), name=f"job-{job.id}", daemon=True).start()
        return job

    def get(self, job_id: str) -> dict[str, Any] | None:
        """A job's record from the shared store (a lost job reads as failed)."""
        record = self.store.get(job_id)
        return None if record is None else _judged(record, self.lease_ttl_s)

    def jobs(self, limit: int = 50) -> list[dict[str, Any]]:
        """Newest first, every replica's."""
        return [_judged(r, self.lease_ttl_s) for r in self.store.list(limit)]

    def local(self, job_id: str) -> Job | None:
        """A job this replica runs (with its child's pid)."""
        return self._local.get(job_id)

    def kill(self, job_id: str) -> None:
        """SIGKILL a job's child process (tests; an operator's last resort)."""
        proc = self._procs.get(job_id)
        if proc is not None:
            proc.kill()

    def wait(self, job_id: str, timeout: float) -> dict[str, Any] | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = self.get(job_id)
            if job is None or job["state"] not in ACTIVE:
                return job
            time.sleep(0.1)
        return self.get(job_id)

    # -- running a job (this replica) -------------------------------------------------
    def _run(self, job: Job) -> None:
        job.state, job.started_at = "running", time.time()
        self._save(job)
        beat = threading.Event()
        threading.Thread(target=self._heartbeat, args=(job, beat), daemon=True).start()
        try:
            self._child(job)
        finally:
            beat.set()
            self.store.release(self.scope, job.id)

    def _child(self, job: Job) -> None:
        env = {**os.environ, "CREDLOC_DIE_WITH_PARENT": "1"}
        try:
            proc = subprocess.Popen(list(self._command(job.kind, job.params)), stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, bufsize=1, env=env)  # fmt: skip
        except OSError as exc:
            self._finish(job, error=f"could not start the job: {exc}")
            return
        job.pid = proc.pid
        self._procs[job.id] = proc
        self._save(job)
        stderr_lines: deque[str] = deque(maxlen=40)
        drain = threading.Thread(target=lambda: stderr_lines.extend(proc.stderr or ()), daemon=True)
        drain.start()
        for line in proc.stdout or ():
            self._on_line(job, line)
        rc = proc.wait()
        drain.join(5)
        self._procs.pop(job.id, None)
        job.log_tail.extend(s.rstrip() for s in stderr_lines)
        if rc != 0 or job.result is None:
            why = f"exit code {rc}" if rc >= 0 else f"killed by signal {-rc}"
            tail = " | ".join(list(stderr_lines)[-3:]).strip()
            self._finish(
                job, error=f"{job.kind} failed ({why}); the served version is unchanged. {tail}"
            )
            return
        try:
            job.result["served_here"] = self._on_success(job.result) is not False
        except Exception as exc:  # a version that does not load must not be served
            log.exception("the published version failed to load")
            self._finish(
                job, error=f"new version did not load here: {exc}; the old one keeps serving"
            )
            return
        self._finish(job)

    def _heartbeat(self, job: Job, stop: threading.Event) -> None:
        while not stop.wait(self.heartbeat_s):
            try:
                self.store.renew(self.scope, job.id, self.lease_ttl_s)
                job.heartbeat_at = time.time()
                self._save(job)
            except Exception:  # the store is down: the job goes on, its record catches up
                log.warning("job %s: could not renew its lease", job.id, exc_info=True)

    def _on_line(self, job: Job, line: str) -> None:
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            job.log_tail.append(line.rstrip())
            return
        if msg.get("event") == "progress":
            job.progress = {k: v for k, v in msg.items() if k != "event"}
            self._save(job, throttle=0.5)
        elif msg.get("event") == "done":
            job.result = {k: v for k, v in msg.items() if k != "event"}

    def _save(self, job: Job, throttle: float = 0.0) -> None:
        now = time.monotonic()
        if throttle and now - job.saved_at < throttle:
            return
        job.saved_at = now
        try:
            self.store.put(job.to_dict())
        except Exception:
            log.warning("job %s: could not save its record", job.id, exc_info=True)

    def _finish(self, job: Job, error: str | None = None) -> None:
        job.finished_at = time.time()
        job.error = error
        job.state = "failed" if error else "succeeded"
        self._save(job)
        log.info("job %s (%s) %s%s", job.id, job.kind, job.state, f": {error}" if error else "")


def _judged(record: dict[str, Any], ttl_s: float) -> dict[str, Any]:
    """A record that says it is active but has not been renewed for a lease TTL belongs
    to a replica that stopped (killed, or cut off from the store): report it failed."""
    beat = record.get("heartbeat_at") or record.get("created_at") or 0.0
    if record.get("state") in ACTIVE and time.time() - float(beat) > ttl_s:
        record = {**record, "state": "failed",
                  "error": f"lost: replica {record.get('replica')} stopped renewing the job "
                  f"({time.time() - float(beat):.0f} s ago); the served version is unchanged "
                  "unless its result was published"}  # fmt: skip
    return record


def map_scope(name: str, created_at: str) -> str:
    """The lease name of a map: the same on every replica, whatever its mount path."""
    return hashlib.sha256(f"{name}\x1f{created_at}".encode()).hexdigest()[:16]


def cli_command(bundle: Path, scheduler: str | None = None) -> Command:
    """The child process of each job kind: the ``credloc`` command an operator would run."""

    def command(kind: str, params: dict[str, Any]) -> list[str]:
        base = [sys.executable, "-m", "app.cli"]
        tail = ["--progress-json"] + (["--scheduler", scheduler] if scheduler else [])
        if kind == "error-models":
            return [*base, "build-error-models", str(bundle), *tail]
        if kind == "add-traversal":
            return [*base, "add-traversal", str(bundle), str(params["src"]), "--name",
                    str(params["name"]), *tail]  # fmt: skip
        return [*base, "retire-traversal", str(bundle), str(params["name"]), *tail]

    return command
