"""Cross-validation pair runs as cluster tasks (the expensive half of build-error-models).

Each ordered pair (q, m) of database traversals, q localized against m alone, is cut
into chunks of consecutive query rows; one task localizes one chunk
(:func:`localize_pair_rows`) and writes it under ``records/<key>/chunks/``. When every
chunk of a pair is done the client joins them into the pair's file, the same file
:func:`app.pipeline.crossval.pair_run` reads and writes, so evaluations and later
builds reuse it. A killed build resumes: finished pairs and finished chunks of
unfinished pairs are skipped.

A task receives the bundle's path and row numbers only; it opens the bundle on the
worker and keeps one :class:`Localizer` (the database traversal's index and features)
per worker process between tasks of the same database traversal, which is why tasks
are submitted grouped by database traversal.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from app.domain.threads import single_threaded
from app.pipeline.cluster import BatchCluster, Progress, Task, task_key
from app.pipeline.crossval import QueryRun, pair_path, run_from_results
from app.services.localizer import Localizer, LocalizerConfig
from app.storage.bundle import MapBundle, open_bundle

#: query rows per task: ~6 s of matching on one core at the paper preset's ~23 ms per
#: localization, so a 127k-image map is ~1,000 tasks per traversal pair set, not millions
PAIR_CHUNK_ROWS = 256

RowRange = tuple[int, int, int]  # start, stop, step: np.arange(*rows)


def task_config(config: LocalizerConfig | None = None) -> LocalizerConfig:
    """The localizer settings of a pair task: one thread for everything (parallelism
    comes from tasks). Thread counts are not part of the records key: they change how
    fast, not what."""
    return replace(config or LocalizerConfig(), verify_workers=1, torch_threads=1)


def row_chunks(n: int, stride: int, chunk_rows: int) -> list[RowRange]:
    """Consecutive ranges of ``range(0, n, stride)``, ``chunk_rows`` rows each."""
    rows = range(0, n, stride)
    return [
        (rows[i], rows[min(i + chunk_rows, len(rows)) - 1] + 1, stride)
        for i in range(0, len(rows), chunk_rows)
    ]


@dataclass(frozen=True)
class PairPlan:
    """One ordered pair's output file and the chunks it is computed in."""

    query: str
    database: str
    path: Path
    chunks: tuple[RowRange, ...]
    chunk_dir: Path = field(repr=False)

    def chunk_path(self, rows: RowRange) -> Path:
        if len(self.chunks) == 1:
            return self.path  # one chunk: written in place, nothing to join
        return self.chunk_dir / f"{self.path.stem}__r{rows[0]}-{rows[1]}.npz"

    @property
    def done(self) -> bool:
        return self.path.is_file()


def plan_pairs(
    bundle: MapBundle,
    pairs: Sequence[tuple[str, str]],
    cache_dir: Path,
    stride: int = 1,
    chunk_rows: int = PAIR_CHUNK_ROWS,
) -> list[PairPlan]:
    """The plans of ``pairs`` (q, m), grouped by database traversal m."""
    if stride < 1 or chunk_rows < 1:
        raise ValueError(f"pair stride and chunk size must be >= 1, got {stride}, {chunk_rows}")
    first_seen = {m: i for i, (_, m) in reversed(list(enumerate(pairs)))}
    order = sorted(pairs, key=lambda p: first_seen[p[1]])  # stable: q order kept within m
    return [
        PairPlan(
            q,
            m,
            pair_path(cache_dir, bundle, q, m, stride),
            tuple(row_chunks(len(bundle.table(q)), stride, chunk_rows)),
            cache_dir / "chunks",
        )  # fmt: skip
        for q, m in order
    ]


def pair_tasks(
    bundle: MapBundle, plans: Sequence[PairPlan], config: LocalizerConfig, key: str
) -> tuple[list[Task], int]:
    """Tasks for the chunks not on disk yet, and how many chunks are (done already)."""
    tasks: list[Task] = []
    done = 0
    for plan in plans:
        for rows in plan.chunks:
            out = plan.chunk_path(rows)
            if plan.done or out.is_file():
                done += 1
                continue
            tasks.append(Task(
                key=task_key("pair", bundle.root.resolve(), out.name),
                fn=localize_pair_rows,
                args=(str(bundle.root), plan.query, plan.database, rows, str(out), config, key),
                label=f"{plan.query} -> {plan.database} [{rows[0]}:{rows[1]}]",
            ))  # fmt: skip
    return tasks, done


def join_chunks(plan: PairPlan) -> QueryRun:
    """Join a pair's chunk files into its pair file (then remove the chunks)."""
    if plan.done:
        return QueryRun.load(plan.path)
    parts = [plan.chunk_path(rows) for rows in plan.chunks]
    run = QueryRun.concat([QueryRun.load(p) for p in parts])
    run.save(plan.path)
    for p in parts:
        if p != plan.path:
            p.unlink(missing_ok=True)
    return run


def compute_pairs(
    cluster: BatchCluster,
    bundle: MapBundle,
    pairs: Sequence[tuple[str, str]],
    cache_dir: Path,
    key: str,
    *,
    stride: int = 1,
    config: LocalizerConfig | None = None,
    progress: Progress | None = None,
    chunk_rows: int = PAIR_CHUNK_ROWS,
    extra: Sequence[Task] = (),
) -> dict[str, int]:
    """Make sure every pair run of ``pairs`` is on disk, computing the missing chunks
    on ``cluster``. ``extra`` tasks (e.g. condition statistics) run in the same batch.

    Returns counts: pairs, chunk tasks run, chunks found done.
    """
    plans = plan_pairs(bundle, pairs, cache_dir, stride, chunk_rows)
    tasks, done = pair_tasks(bundle, plans, task_config(config), key)
    total = done + len(tasks) + len(extra)
    cluster.run([*tasks, *extra], progress, done=done, total=total)
    for plan in plans:
        join_chunks(plan)
    return {"pairs": len(plans), "tasks": len(tasks), "cached_chunks": done}


# -- on the worker ------------------------------------------------------------------------
_localizers: dict[tuple[object, ...], Localizer] = {}
_localizers_lock = threading.Lock()


def _task_localizer(
    bundle: MapBundle, database: str, config: LocalizerConfig, key: str
) -> Localizer:
    """This worker's localizer for ``database`` (kept for the next task of that traversal)."""
    ident = (str(bundle.root.resolve()), database, config, key,
             tuple((t, bundle.fingerprint(t)) for t in bundle.traversal_names()))  # fmt: skip
    with _localizers_lock:
        loc = _localizers.get(ident)
        if loc is None:
            for old in _localizers.values():
                old.close()
            _localizers.clear()
            loc = Localizer.from_bundle(bundle, traversals=[database], config=config)
            _localizers[ident] = loc
        return loc


def localize_pair_rows(
    bundle_root: str,
    query: str,
    database: str,
    rows: RowRange,
    out: str,
    config: LocalizerConfig,
    key: str,
) -> int:
    """Task: localize query rows ``np.arange(*rows)`` against ``database`` alone from
    their stored features; write the run to ``out`` (atomically). Returns the row count.

    ``key`` is the records key the client computed (it names the settings these runs
    belong to); the worker's localizer is rebuilt when it changes.
    """
    single_threaded()
    path = Path(out)
    idx = np.arange(*rows)
    if path.is_file():  # a retry after the first attempt finished: nothing to redo
        return len(idx)
    bundle = open_bundle(bundle_root)
    loc = _task_localizer(bundle, database, config, key)
    ids = loc.bundle.table(query).image_id
    results = [loc.localize_stored(query, str(ids[i]), [database]) for i in idx]
    run_from_results(loc.bundle, query, [database], results, rows=idx).save(path)
    return len(idx)
