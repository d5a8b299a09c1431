"""Thread pools of the numeric libraries, set once per process.

torch (XFeat, the matcher) runs on its own OpenMP pool. numpy's OpenBLAS has a
second, pthreads pool whose workers busy-wait for a while after every call; on a
2-core machine, the small numpy products of a query (VLAD assignment, PCA) left
those workers spinning through the next torch product and doubled the match stage
(measured: 74 -> 130 ms at 27 candidates). The query path therefore runs BLAS on one
thread; build steps with large products (k-means, PCA fit) keep the default.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator

import torch
from threadpoolctl import ThreadpoolController

_lock = threading.Lock()
_torch_threads: int | None = None
_blas_limited = False


def default_torch_threads() -> int:
    """``OMP_NUM_THREADS`` when it is set to a positive integer, else cores, at most 4.

    torch.set_num_threads overrides the environment, so without this a process started
    with ``OMP_NUM_THREADS=1`` (one of several sharing the cores) still ran a pool per
    core, and OpenMP threads barrier-waiting on a descheduled sibling made each step
    many times slower (docs/service.md, "Threads and replicas per host").
    """
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return max(1, min(4, os.cpu_count() or 1))


def configure_torch_threads(n: int | None = None) -> int:
    """Set torch's intra-op threads once per process (default: :func:`default_torch_threads`).

    A localisation request is small, so a handful of threads saturates it; more
    threads than cores only adds contention between concurrent requests.
    """
    global _torch_threads
    n = n or default_torch_threads()
    with _lock:
        if _torch_threads != n:
            torch.set_num_threads(n)
            with contextlib.suppress(RuntimeError):
                torch.set_num_interop_threads(1)  # only allowed before any parallel work
            _torch_threads = n
    return n


def limit_blas_threads() -> None:
    """Run every loaded BLAS (numpy's, faiss's) on one thread from now on."""
    global _blas_limited
    with _lock:
        if not _blas_limited:
            import faiss  # noqa: F401  (load its BLAS so the limit reaches it too)
            import numpy  # noqa: F401

            ThreadpoolController().limit(limits=1, user_api="blas")
            _blas_limited = True


def single_threaded() -> None:
    """One thread for torch, every BLAS and OpenCV in this process (a batch task).

    A batch task gets its parallelism from other tasks (workers, processes, machines);
    one thread each keeps them from oversubscribing a node's cores and makes a task's
    arithmetic the same wherever it runs. Idempotent and cheap to call per task.
    """
    import cv2

    configure_torch_threads(1)
    limit_blas_threads()
    cv2.setNumThreads(1)


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """torch, every BLAS and OpenMP on one thread inside the block, restored after.

    The build's own numeric steps (the vocabulary pilot, k-means, PCA, projections,
    index construction) run inside it, so they give the same bits in any process:
    a client started from a shell, from a test, or with the single-thread environment
    a Dask nanny leaves behind (OMP/OPENBLAS/MKL_NUM_THREADS=1) alike. (A 2-thread
    SVD and a 1-thread one round differently; HNSW construction is not deterministic
    on several threads at all.)
    """
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    with threadpool_limits(limits=1):
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(before)
