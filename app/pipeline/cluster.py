"""Batch work on Dask: the one module of credloc that imports ``dask.distributed``.

The build steps (``mapbuild``, ``modelbuild``, ``addtraversal``) describe their work
as :class:`Task` s: a plain, importable function of paths and small arguments that
reads its inputs from the bundle and writes its output atomically under a name made
of those inputs, so a rerun skips it and a retried run cannot tear it. Large arrays
never travel through the scheduler; paths and counts do. This module only submits
tasks, follows their futures with a progress callback and gathers the small results.

Where they run:

* **embedded** (default): a ``LocalCluster`` of one single-threaded worker process
  per core, started for the build and stopped after it;
* **a cluster** (``--scheduler tcp://HOST:8786`` or ``CREDLOC_DASK_SCHEDULER``): the
  workers of an existing ``dask scheduler``. They must import the same credloc
  version and see the bundle at the same path (a shared file system): a task
  receives the bundle's path, not its contents.

The same task code runs in both, each task on one thread of torch, BLAS and OpenCV
(``app.domain.threads.single_threaded``), so the outputs are bit-identical wherever
they ran. A worker that dies mid-task (killed, OOM) is replaced by the scheduler,
which runs its tasks again elsewhere; after ``distributed.scheduler.allowed-failures``
deaths on one task the build fails with that task named.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("credloc.cluster")
#: what distributed.nanny.pre-spawn-environ sets for its workers (one thread each)
_NANNY_ENV = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MALLOC_TRIM_THRESHOLD_",
)

#: (done, total, item): what the CLI turns into a tqdm bar or JSON progress lines
Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Task:
    """One unit of batch work.

    Attributes
    ----------
    key
        Unique name built from the task's inputs (the Dask key: two builds that
        submit the same work to one cluster share it).
    fn
        Importable module-level function; called as ``fn(*args)`` on a worker.
    args
        Small, picklable arguments: paths, names, row ranges, settings.
    label
        What the progress line shows while it runs.
    """

    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    label: str


class BatchError(RuntimeError):
    """A task failed (the message names it); the build stops, finished outputs stay."""


def task_key(kind: str, *parts: object) -> str:
    """A readable Dask key: ``kind-<hash of parts>``, stable across runs and machines."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).hexdigest()[:20]
    return f"credloc-{kind}-{digest}"


class BatchCluster:
    """Where a build's tasks run: an embedded LocalCluster or an existing scheduler.

    Nothing starts until the first :meth:`run` that has tasks (a build whose outputs
    are all cached never starts workers); :meth:`close` (or leaving
    :func:`batch_cluster`) stops an embedded cluster and disconnects from a remote one.
    """

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None) -> None:
        self.scheduler = scheduler or None
        self.n_workers = n_workers or default_workers()
        self._client: Any = None
        self._cluster: Any = None

    @property
    def embedded(self) -> bool:
        return self.scheduler is None

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (connects or starts the cluster on first use)."""
        if self._client is None:
            self._client, self._cluster = _connect(self.scheduler, self.n_workers)
        return self._client

    def __enter__(self) -> BatchCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None

    def run(
        self,
        tasks: Sequence[Task],
        progress: Progress | None = None,
        done: int = 0,
        total: int | None = None,
    ) -> dict[str, Any]:
        """Run ``tasks``; return {key: result} once all finished.

        ``done`` / ``total`` let a caller count work it skipped (cached outputs) in the
        progress it shows. The first task that raises stops the build: the others
        are cancelled and :class:`BatchError` names the failed one.
        """
        from distributed import as_completed

        total = len(tasks) + done if total is None else total
        if progress is not None:
            progress(done, total, "cached" if done else "starting")
        if not tasks:
            return {}
        client = self.client
        futures = {client.submit(t.fn, *t.args, key=t.key, pure=False): t for t in tasks}
        results: dict[str, Any] = {}
        try:
            for future in as_completed(futures, loop=client.loop):
                task = futures[future]
                if future.status != "finished":
                    raise BatchError(f"task {task.label} ({task.key}) failed: {_why(future)}")
                results[task.key] = future.result()
                done += 1
                if progress is not None:
                    progress(done, total, task.label)
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:
                client.cancel(pending)
        return results


def _why(future: Any) -> str:
    try:
        exc = future.exception(timeout=5)
    except Exception as err:  # cancelled or lost: say so rather than hide the first error
        return repr(err)
    return f"{type(exc).__name__}: {exc}"


def default_workers() -> int:
    """Embedded workers: one per core (each task is single-threaded)."""
    return max(1, os.cpu_count() or 1)


@contextmanager
def batch_cluster(
    scheduler: str | None = None, n_workers: int | None = None
) -> Iterator[BatchCluster]:
    """A :class:`BatchCluster` on ``scheduler`` (``tcp://HOST:PORT``), else embedded.

    The embedded cluster has ``n_workers`` (default: one per core) worker processes of
    one thread each and no dashboard; it is shut down on exit. A remote cluster keeps
    running; only this client disconnects.
    """
    cluster = BatchCluster(scheduler, n_workers)
    try:
        yield cluster
    finally:
        cluster.close()


def _connect(scheduler: str | None, n_workers: int) -> tuple[Any, Any]:
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s", set_as_default=False)
        except OSError as exc:
            raise BatchError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
        workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        log.info("batch work on %s (%d workers now)", scheduler, workers)
        return client, None
    kept = {k: os.environ.get(k) for k in _NANNY_ENV}
    try:
        cluster = LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
            silence_logs=logging.ERROR,
        )  # fmt: skip
    finally:  # the nanny sets them in this process to spawn its workers, and leaves them
        for k, v in kept.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    log.info("batch work on an embedded LocalCluster of %d workers", n_workers)
    return Client(cluster, set_as_default=False), cluster
