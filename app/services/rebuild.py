"""Background error-model rebuilds, outside the request path.

A rebuild runs ``credloc build-error-models`` as a child process: it uses its own
core(s), cannot crash the server, and writes a new version beside the served one
(``app/storage/model_versions.py`` stages, validates and only then swaps ``CURRENT``).
The child reports progress as JSON lines on stdout; this module turns them into a
job record the admin API shows. A child that fails or is killed leaves ``CURRENT``
— and so the served models — as they were.
"""

from __future__ import annotations

import json
import logging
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

log = logging.getLogger("credloc.rebuild")


@dataclass
class Job:
    id: str
    kind: str
    state: str = "queued"  # queued | running | succeeded | failed
    created_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    progress: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] | None = None
    error: str | None = None
    log_tail: deque[str] = field(default_factory=lambda: deque(maxlen=40))
    pid: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "state": self.state,
            "created_at": self.created_at,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "progress": self.progress,
            "result": self.result,
            "error": self.error,
            "log_tail": list(self.log_tail)[-10:],
        }


class JobBusy(Exception):
    def __init__(self, job: Job) -> None:
        super().__init__(f"rebuild {job.id} is still {job.state}")
        self.job = job


class RebuildManager:
    """One rebuild at a time per replica; jobs are remembered for the process lifetime.

    ``on_success(result)`` adopts the new version and returns False when this replica
    does not serve it (pinned to a version); the job's result says so in ``served_here``.
    """

    def __init__(
        self,
        command: Callable[[], Sequence[str]],
        on_success: Callable[[dict[str, Any]], bool | None],
    ):
        self._command = command
        self._on_success = on_success
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._procs: dict[str, subprocess.Popen[str]] = {}

    def start(self) -> Job:
        with self._lock:
            active = [j for j in self._jobs.values() if j.state in ("queued", "running")]
            if active:
                raise JobBusy(active[0])
            job = Job(id=uuid.uuid4().hex[:12], kind="error-models")
            self._jobs[job.id] = job
        threading.Thread(
            target=self._run, args=(job,), name=f"rebuild-{job.id}", daemon=True
        ).start()
        return job

    def get(self, job_id: str) -> Job | None:
        return self._jobs.get(job_id)

    def jobs(self) -> list[Job]:
        return sorted(self._jobs.values(), key=lambda j: j.created_at)

    def kill(self, job_id: str) -> None:
        proc = self._procs.get(job_id)
        if proc is not None:
            proc.kill()

    def wait(self, job_id: str, timeout: float) -> Job:
        deadline = time.monotonic() + timeout
        job = self._jobs[job_id]
        while job.state in ("queued", "running") and time.monotonic() < deadline:
            time.sleep(0.05)
        return job

    def _run(self, job: Job) -> None:
        job.state, job.started_at = "running", time.time()
        try:
            proc = subprocess.Popen(
                list(self._command()),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
        except OSError as exc:
            self._finish(job, error=f"could not start the rebuild: {exc}")
            return
        job.pid = proc.pid
        self._procs[job.id] = proc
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
            self._finish(job, error=f"rebuild failed ({why}); old models keep serving. {tail}")
            return
        try:
            job.result["served_here"] = self._on_success(job.result) is not False
        except Exception as exc:  # a version that does not load must not be served
            log.exception("rebuilt models failed to load")
            self._finish(job, error=f"new version did not load: {exc}; old models keep serving")
            return
        self._finish(job)

    def _on_line(self, job: Job, line: str) -> None:
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            job.log_tail.append(line.rstrip())
            return
        if msg.get("event") == "progress":
            job.progress = {k: v for k, v in msg.items() if k != "event"}
        elif msg.get("event") == "done":
            job.result = {k: v for k, v in msg.items() if k != "event"}

    def _finish(self, job: Job, error: str | None = None) -> None:
        job.finished_at = time.time()
        job.error = error
        job.state = "failed" if error else "succeeded"
        log.info("rebuild %s %s%s", job.id, job.state, f": {error}" if error else "")


def cli_command(bundle: Path) -> list[str]:
    return [sys.executable, "-m", "app.cli", "build-error-models", str(bundle), "--progress-json"]
