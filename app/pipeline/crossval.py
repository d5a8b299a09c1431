"""Cross-validation: localize traversals against each other and record the errors.

Two kinds of runs, both reusing the features stored in the bundle (nothing is
extracted twice) and both cached under ``records/<key>/`` so refits and re-evaluations
do not match again (``key`` hashes everything that changes a result: feature preset,
index build, localizer settings):

* **pair records** (what error models are fitted on): every image of query traversal
  q localized against database traversal m *alone*, for every ordered pair q != m;
  one file per pair, so an interrupted build resumes where it stopped.
* **query runs** (what evaluations score): every image of a held-out traversal
  localized against a set of database traversals at once, exactly as the service
  does, optionally with corrupted frames (re-extracted from the corrupted image).

The error of a fix is ``delta = predicted - true`` in the map frame, expressed in the
ego frame of the *matched map image* (``R(heading_match)^T delta``): at query time the
matched image's heading is all that is known, so fitting uses the same frame.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from app.domain.error_model.records import ErrorRecords
from app.domain.types import LocalizationResult, rotation
from app.services.localizer import Localizer, LocalizerConfig
from app.storage.atomic import atomic_write
from app.storage.bundle import MapBundle
from app.storage.globals import vocabulary_checksum

log = logging.getLogger("credloc.crossval")

Progress = Callable[[int, int, str], None]
RUN_FORMAT_VERSION = 1
RECORDS_KEY_FORMAT = 2  # 2: vocabulary checksum instead of build stamps; traversals in names


def records_key(bundle: MapBundle, config: LocalizerConfig, preset: str | None = None) -> str:
    """Hash of what changes a localization result besides the two traversals' own data:
    feature preset, vocabulary (centroids + PCA), index kind, localizer settings.

    A pair's file name adds the fingerprints of its two traversals (:func:`pair_path`),
    so adding or retiring a traversal leaves every other pair's records valid.
    """
    cfg = asdict(config)
    for name in ("verify_workers", "torch_threads", "limits"):  # how fast, not what
        cfg.pop(name, None)
    if cfg.get("verify_each_traversal"):  # the default: keys of runs cached before it stay
        cfg.pop("verify_each_traversal")
    index = bundle.manifest.stages.get("index", {}).get("signature", {})
    payload = {
        "preset": preset or bundle.manifest.feature_preset,
        "vocabulary": vocabulary_checksum(bundle.vocabulary_dir),
        "index": {k: index.get(k) for k in ("index_kind", "seed")},
        "localizer": cfg,
        "run_format": RUN_FORMAT_VERSION,
        "key_format": RECORDS_KEY_FORMAT,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[
        :16
    ]


def pair_path(cache_dir: Path, bundle: MapBundle, query: str, db: str, stride: int = 1) -> Path:
    """Where the pair run (query against db alone, every stride-th frame) is cached."""
    suffix = "" if stride == 1 else f"__s{stride}"
    both = hashlib.sha256(f"{bundle.fingerprint(query)}:{bundle.fingerprint(db)}".encode())
    return cache_dir / f"pair__{query}__{db}{suffix}__{both.hexdigest()[:8]}.npz"


def ego_error(
    fix_xy: npt.NDArray[np.float64], true_xy: npt.NDArray[np.float64], heading: float
) -> npt.NDArray[np.float64]:
    """delta = fix - truth rotated into the ego frame of heading: R(heading)^T delta."""
    return np.asarray(rotation(heading).T @ (np.asarray(fix_xy) - np.asarray(true_xy)))


@dataclass(frozen=True)
class QueryRun:
    """Per-frame results of localizing one query traversal against a database set."""

    query_traversal: str
    query_condition: str
    database: tuple[str, ...]
    timestamp: npt.NDArray[np.float64]
    true_xy: npt.NDArray[np.float64]  # (N, 2)
    true_heading: npt.NDArray[np.float64]
    status: npt.NDArray[np.str_]
    fix_xy: npt.NDArray[np.float64]  # (N, 2), NaN for no-fix
    match_traversal: npt.NDArray[np.str_]  # "" for no-fix
    match_heading: npt.NDArray[np.float64]
    n_kpm: npt.NDArray[np.int64]
    corrupted: npt.NDArray[np.bool_]

    @property
    def ok(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.status == "ok")

    def error_map(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.fix_xy - self.true_xy)

    def to_records(
        self, db_conditions: dict[str, str], query_condition: Sequence[str] | None = None
    ) -> ErrorRecords:
        """As error records: db = the matched traversal, error in its image's ego frame.

        ``query_condition`` overrides the (true) condition per frame, e.g. with the
        condition a classifier estimated, which is all the service knows.
        """
        n = len(self.status)
        err = np.full((n, 2), np.nan)
        for i in np.flatnonzero(self.ok):
            err[i] = ego_error(self.fix_xy[i], self.true_xy[i], float(self.match_heading[i]))
        qc = np.asarray(
            query_condition if query_condition is not None else [self.query_condition] * n
        )
        return ErrorRecords(
            n_kpm=self.n_kpm,
            err_ego=err,
            db_traversal=self.match_traversal,
            query_traversal=np.full(n, self.query_traversal),
            db_condition=np.array([db_conditions.get(t, "") for t in self.match_traversal]),
            query_condition=qc,
            status=self.status,
        )

    def save(self, path: Path) -> None:
        """Write atomically (a unique temporary file, then rename): two tasks writing the
        same run (a retry beside a slow first try) leave one whole file."""
        arrays = dict(
            format_version=RUN_FORMAT_VERSION, query_traversal=self.query_traversal,
            query_condition=self.query_condition, database=np.array(self.database), timestamp=self.timestamp,
            true_xy=self.true_xy, true_heading=self.true_heading, status=self.status, fix_xy=self.fix_xy,
            match_traversal=self.match_traversal, match_heading=self.match_heading, n_kpm=self.n_kpm,
            corrupted=self.corrupted,
        )  # fmt: skip
        atomic_write(path, lambda fh: np.savez(fh, **cast(dict[str, Any], arrays)))

    @classmethod
    def concat(cls, runs: Sequence[QueryRun]) -> QueryRun:
        """Runs of consecutive row ranges of one query traversal against one database, joined."""
        if not runs:
            raise ValueError("no runs to join")
        first = runs[0]

        def cat(name: str) -> npt.NDArray[Any]:
            return np.concatenate([getattr(r, name) for r in runs])

        return cls(
            first.query_traversal, first.query_condition, first.database, cat("timestamp"),
            cat("true_xy"), cat("true_heading"), cat("status"), cat("fix_xy"),
            cat("match_traversal"), cat("match_heading"), cat("n_kpm"), cat("corrupted"),
        )  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> QueryRun:
        with np.load(path, allow_pickle=False) as z:
            if int(z["format_version"]) != RUN_FORMAT_VERSION:
                raise ValueError(
                    f"{path}: query run format {int(z['format_version'])} not supported"
                )
            return cls(
                str(z["query_traversal"]), str(z["query_condition"]), tuple(str(t) for t in z["database"]),
                z["timestamp"], z["true_xy"], z["true_heading"], z["status"], z["fix_xy"],
                z["match_traversal"], z["match_heading"], z["n_kpm"], z["corrupted"],
            )  # fmt: skip


def run_from_results(
    bundle: MapBundle, query: str, database: Sequence[str], results: Sequence[LocalizationResult],
    corrupted: npt.NDArray[np.bool_] | None = None, rows: npt.NDArray[np.int64] | None = None,
) -> QueryRun:  # fmt: skip
    """``results[i]`` belongs to table row ``rows[i]`` (all rows in order by default)."""
    table = bundle.table(query)
    if rows is not None:
        table = table.subset(rows)
    n = len(results)
    fix = np.full((n, 2), np.nan)
    match_t = np.full(n, "", dtype=object)
    match_h = np.zeros(n)
    kpm = np.zeros(n, dtype=np.int64)
    for i, r in enumerate(results):
        if r.winner is not None:
            fix[i] = r.winner.pose.xy
            match_t[i], match_h[i], kpm[i] = (
                r.winner.traversal,
                r.winner.pose.heading,
                r.winner.n_kpm,
            )
        elif r.candidates:
            kpm[i] = r.candidates[0].n_kpm
    return QueryRun(
        query, table.condition, tuple(database), table.timestamp.copy(), table.positions.copy(),
        table.heading.copy(), np.array([r.status for r in results]), fix, match_t.astype(np.str_), match_h,
        kpm, np.zeros(n, bool) if corrupted is None else corrupted,
    )  # fmt: skip


def _localize_stored_all(
    localizer: Localizer, query: str, database: Sequence[str], workers: int,
    rows: npt.NDArray[np.int64] | None = None,
) -> list[LocalizationResult]:  # fmt: skip
    ids = [str(i) for i in localizer.bundle.table(query).image_id]
    if rows is not None:
        ids = [ids[i] for i in rows]

    def one(image_id: str) -> LocalizationResult:
        return localizer.localize_stored(query, image_id, list(database))

    # MNN (torch) and MAGSAC (OpenCV) release the GIL: threads keep both cores busy
    with ThreadPoolExecutor(max(1, workers), "credloc-xval") as pool:
        return list(pool.map(one, ids))


def pair_run(
    localizer: Localizer, cache_dir: Path, query: str, db: str, workers: int = 2, stride: int = 1
) -> QueryRun:
    """Query traversal against one database traversal (cached per pair).

    ``stride`` > 1 localizes every stride-th query frame only: on long traversals
    consecutive frames ~1 m apart give nearly the same error, so a stride of 2-3
    keeps the records' distribution and divides the matching time. The batch build
    computes the same runs as cluster tasks (``app/pipeline/pairs.py``) into the same
    files.
    """
    if stride < 1:
        raise ValueError(f"pair stride must be >= 1, got {stride}")
    path = pair_path(cache_dir, localizer.bundle, query, db, stride)
    if path.is_file():
        return QueryRun.load(path)
    rows = np.arange(0, len(localizer.bundle.table(query)), stride)
    results = _localize_stored_all(localizer, query, [db], workers, rows)
    run = run_from_results(localizer.bundle, query, [db], results, rows=rows)
    run.save(path)
    return run


def traversal_conditions(bundle: MapBundle) -> dict[str, str]:
    """Every traversal's condition label, as records carry it."""
    return {t: bundle.info(t).condition for t in bundle.traversal_names()}


def collect_records(
    bundle: MapBundle,
    traversals: Sequence[str],
    pair: Callable[[str, str], QueryRun],
    source: str = "pairs",
    progress: Progress | None = None,
) -> ErrorRecords:
    """Cross-validation records among ``traversals`` from their pair runs.

    ``pair(q, m)`` gives the run of q against m (cached, or computed). ``source``
    "pairs": every ordered pair (q, m), q != m; "winners": per query traversal q,
    each frame's winner among its pair runs against all the others.
    """
    pairs = [(q, m) for q in traversals for m in traversals if q != m]
    runs: dict[str, list[QueryRun]] = {q: [] for q in traversals}
    for k, (q, m) in enumerate(pairs):
        runs[q].append(pair(q, m))
        if progress is not None:
            progress(k + 1, len(pairs), f"{q} -> {m}")
    conditions = traversal_conditions(bundle)
    if source == "winners":
        return ErrorRecords.concat(
            [winner_run(r).to_records(conditions) for r in runs.values() if r]
        )
    return ErrorRecords.concat([r.to_records(conditions) for rs in runs.values() for r in rs])


def winner_run(runs: Sequence[QueryRun]) -> QueryRun:
    """Per frame, the pair whose database won: most inliers among the fixes (else among all).

    ``runs`` are one query traversal's pair runs against each database traversal, on
    the same frames. The result is what localizing against all of them at once gives
    (per-traversal retrieval is the same top-n either way), built without matching again.
    """
    if not runs:
        raise ValueError("no pair runs to pick winners from")
    first = runs[0]
    kpm = np.stack([r.n_kpm for r in runs])  # (M, N)
    ok = np.stack([r.ok for r in runs])
    score = np.where(ok, kpm, -1)  # a fix beats every no-fix
    pick = np.where(ok.any(axis=0), score.argmax(axis=0), kpm.argmax(axis=0))
    cols = np.arange(kpm.shape[1])

    def take(name: str) -> npt.NDArray[Any]:
        return np.stack([getattr(r, name) for r in runs])[pick, cols]

    return QueryRun(
        first.query_traversal, first.query_condition, tuple(t for r in runs for t in r.database),
        first.timestamp, first.true_xy, first.true_heading, take("status"), take("fix_xy"),
        take("match_traversal"), take("match_heading"), take("n_kpm"), first.corrupted,
    )  # fmt: skip


def database_signature(database: Sequence[str]) -> str:
    return hashlib.sha256(",".join(sorted(database)).encode()).hexdigest()[:10]


Corrupter = Callable[[npt.NDArray[np.uint8], int], npt.NDArray[np.uint8]]


def query_run(
    localizer: Localizer,
    cache_dir: Path,
    query: str,
    database: Sequence[str],
    corrupt: tuple[str, npt.NDArray[np.int64], Corrupter] | None = None,
    workers: int = 2,
    stride: int = 1,
) -> QueryRun:
    """A held-out traversal localized against ``database`` as the service would.

    ``corrupt`` = (name, frame indices, fn(image, index) -> image): those frames are
    decoded, corrupted and re-extracted; every other frame uses its stored features.
    ``stride`` > 1 runs every stride-th frame only (summaries; filters need stride 1).
    """
    import cv2

    tag = ("clean" if corrupt is None else corrupt[0]) + ("" if stride == 1 else f"__s{stride}")
    path = cache_dir / f"run__{query}__{database_signature(database)}__{tag}.npz"
    if path.is_file():
        run = QueryRun.load(path)
        if run.database == tuple(database):
            return run
    n = len(localizer.bundle.table(query))
    bad = np.zeros(n, bool)
    if corrupt is not None:
        bad[np.asarray(corrupt[1], dtype=np.int64)] = True
    ids = [str(i) for i in localizer.bundle.table(query).image_id]

    def one(i: int) -> LocalizationResult:
        if not bad[i]:
            return localizer.localize_stored(query, ids[i], list(database))
        assert corrupt is not None
        img = cast(
            npt.NDArray[np.uint8],  # IMREAD_COLOR decodes to 8-bit BGR
            cv2.imread(str(localizer.bundle.image_path(query, i)), cv2.IMREAD_COLOR),
        )
        return localizer.localize_image(corrupt[2](img, i), list(database))

    rows = np.arange(0, n, stride)
    with ThreadPoolExecutor(max(1, workers), "credloc-qrun") as pool:
        results = list(pool.map(one, rows))
    run = run_from_results(localizer.bundle, query, database, results, bad[rows], rows=rows)
    run.save(path)
    return run


# -- weak fixes: a no-fix frame's best verified candidate below the localizer's floor ---
WEAK_FORMAT_VERSION = 1


def weak_path(cache_dir: Path, bundle: MapBundle, query: str, db: str, stride: int = 1) -> Path:
    """Where a pair run's weak candidates are cached (beside the pair run itself)."""
    pair = pair_path(cache_dir, bundle, query, db, stride)
    return pair.with_name("weak__" + pair.name.removeprefix("pair__"))


@dataclass(frozen=True)
class WeakCandidates:
    """Per frame of a pair run, the best verified candidate of a ``no_fix`` frame (the one
    the localizer's floor turned down): position, matched heading and traversal; NaN /
    "" where the frame has a fix or no verified candidate at all. n_kpm is the run's."""

    fix_xy: npt.NDArray[np.float64]  # (N, 2)
    match_heading: npt.NDArray[np.float64]
    match_traversal: npt.NDArray[np.str_]
    n_kpm: npt.NDArray[np.int64]
    min_kpm: int = 1  # frames of the run below this n_kpm were not matched again

    def save(self, path: Path) -> None:
        arrays = dict(format_version=WEAK_FORMAT_VERSION, fix_xy=self.fix_xy,
                      match_heading=self.match_heading, match_traversal=self.match_traversal,
                      n_kpm=self.n_kpm, min_kpm=self.min_kpm)  # fmt: skip
        atomic_write(path, lambda fh: np.savez(fh, **cast(dict[str, Any], arrays)))

    @classmethod
    def load(cls, path: Path) -> WeakCandidates:
        with np.load(path, allow_pickle=False) as z:
            if int(z["format_version"]) != WEAK_FORMAT_VERSION:
                raise ValueError(f"{path}: weak candidates format {int(z['format_version'])}")
            return cls(z["fix_xy"], z["match_heading"], z["match_traversal"], z["n_kpm"],
                       int(z["min_kpm"]))  # fmt: skip


def weak_candidates(
    localizer: Localizer, run: QueryRun, query: str, db: str, stride: int = 1, workers: int = 2,
    min_kpm: int = 1,
) -> WeakCandidates:  # fmt: skip
    """Localize ``run``'s no-fix frames whose best candidate has n_kpm >= ``min_kpm``
    again with ``localizer`` (built with ``min_inliers=0``, so its winner is the
    candidate the floor turned down): only those frames are matched, with the stored
    features, as the pair run matched them."""
    if localizer.config.inlier_floor != 0:
        raise ValueError("weak candidates need a localizer with min_inliers=0")
    n = len(run.status)
    xy = np.full((n, 2), np.nan)
    heading = np.full(n, np.nan)
    trav = np.full(n, "", dtype=object)
    frames = np.flatnonzero(~run.ok & (run.n_kpm >= max(1, min_kpm)))
    rows = frames * stride  # pair-run frame k is table row k * stride
    results = _localize_stored_all(localizer, query, [db], workers, rows)
    for k, r in zip(frames, results, strict=True):
        if r.winner is not None and r.winner.n_kpm > 0:
            xy[k], heading[k], trav[k] = r.winner.pose.xy, r.winner.pose.heading, r.winner.traversal
    return WeakCandidates(xy, heading, trav.astype(np.str_), run.n_kpm.copy(), max(1, min_kpm))


def with_weak_fixes(run: QueryRun, weak: WeakCandidates, floor: int) -> QueryRun:
    """``run`` with every no-fix frame whose turned-down candidate has n_kpm >= ``floor``
    answered as a fix (what a localizer with that floor answers; the error model's
    bins of such n_kpm must have been fitted on records at the same floor)."""
    if floor < weak.min_kpm:
        raise ValueError(f"weak candidates cover n_kpm >= {weak.min_kpm}, not {floor}")
    take = ~run.ok & ~np.isnan(weak.fix_xy[:, 0]) & (run.n_kpm >= floor)
    if not take.any():
        return run
    status = np.where(take, "ok", run.status).astype(run.status.dtype)
    fix = np.where(take[:, None], weak.fix_xy, run.fix_xy)
    trav = np.where(take, weak.match_traversal, run.match_traversal).astype(np.str_)
    heading = np.where(take, weak.match_heading, run.match_heading)
    return replace(run, status=status, fix_xy=fix, match_traversal=trav, match_heading=heading)
