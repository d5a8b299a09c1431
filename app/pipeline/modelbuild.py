"""Build a version of the per-traversal sensor error models of a map bundle.

``build_error_models`` runs the cross-validation (``crossval.py``), fits one model
per database traversal (``app/domain/error_model``), fits the query-condition
classifier, scores itself by leave-one-traversal-out, and commits a new version
(``app/storage/model_versions.py``: staged, validated, then named in CURRENT).
The held-out scoring here (``Workspace``, ``evaluate_heldout``) is shared with the
evaluation behind ``credloc evaluate calibration`` (``app/evaluation/calibration.py``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import numpy.typing as npt

from app.domain.calibration.metrics import (
    CoverageScores,
    block_length,
    calibration_report,
    coverage_warnings,
)
from app.domain.calibration.plots import ece_table_markdown, reliability_diagram
from app.domain.condition import ConditionClassifier, image_statistics
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.fit import fit_error_models, fit_traversal, pair_offsets, resolved
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.traversal import TraversalErrorModel
from app.domain.threads import single_threaded
from app.pipeline.cluster import BatchCluster, Progress, Task, batch_cluster, task_key
from app.pipeline.crossval import (
    QueryRun,
    WeakCandidates,
    collect_records,
    pair_path,
    pair_run,
    query_run,
    records_key,
    traversal_conditions,
    weak_candidates,
    weak_path,
    winner_run,
    with_weak_fixes,
)
from app.pipeline.pairs import PAIR_CHUNK_ROWS, compute_pairs
from app.pipeline.support import RunSupport, run_support, served_scores
from app.services.localizer import Localizer, LocalizerConfig
from app.services.served_models import KINDS, ErrorModelSet
from app.storage.atomic import atomic_write, atomic_write_json
from app.storage.bundle import MapBundle, open_bundle
from app.storage.map_versions import record_map_version
from app.storage.model_versions import ErrorModelStore

log = logging.getLogger("credloc.modelbuild")


# -- condition classifier -------------------------------------------------------------
def condition_path(bundle: MapBundle, traversal: str, cache_dir: Path) -> Path:
    return cache_dir / "condition" / f"{traversal}__{bundle.fingerprint(traversal)[:8]}.npy"


def condition_statistics(
    bundle: MapBundle, traversal: str, cache_dir: Path
) -> npt.NDArray[np.float64]:
    """image_statistics of every image of a traversal (cached; they depend on pixels only)."""
    path = condition_path(bundle, traversal, cache_dir)
    if path.is_file():
        return np.load(path)
    stats = np.array(
        [
            image_statistics(
                cast(
                    npt.NDArray[np.uint8],  # IMREAD_COLOR decodes to 8-bit BGR
                    cv2.imread(str(bundle.image_path(traversal, i)), cv2.IMREAD_COLOR),
                )
            )
            for i in range(len(bundle.table(traversal)))
        ]
    )
    atomic_write(path, lambda fh: np.save(fh, stats))
    return stats


def condition_task(bundle_root: str, traversal: str, cache_dir: str) -> int:
    """Task: cache one traversal's condition statistics; returns its image count."""
    single_threaded()
    return len(condition_statistics(open_bundle(bundle_root), traversal, Path(cache_dir)))


def condition_tasks(bundle: MapBundle, traversals: Sequence[str], cache_dir: Path) -> list[Task]:
    """Tasks for the traversals whose condition statistics are not cached yet."""
    return [
        Task(
            task_key("condition", bundle.root.resolve(), condition_path(bundle, t, cache_dir)),
            condition_task,
            (str(bundle.root), t, str(cache_dir)),
            f"condition {t}",
        )  # fmt: skip
        for t in traversals
        if not condition_path(bundle, t, cache_dir).is_file()
    ]


def fit_condition_classifier(
    bundle: MapBundle, traversals: Sequence[str], cache_dir: Path
) -> ConditionClassifier:
    feats = [condition_statistics(bundle, t, cache_dir) for t in traversals]
    labels = [
        bundle.info(t).condition
        for t, f in zip(traversals, feats, strict=True)
        for _ in range(len(f))
    ]
    return ConditionClassifier.fit(np.concatenate(feats), labels)


# -- held-out evaluation ----------------------------------------------------------------
@dataclass
class Workspace:
    """What the cross-validation of one bundle shares: caches, conditions, a localizer.

    The localizer (every traversal of ``traversals`` loaded) is only built when a run
    is not cached yet; a build computes its pair runs as cluster tasks first.
    """

    bundle: MapBundle
    cache_dir: Path
    traversals: list[str]
    workers: int = 2
    stride: int = 1  # pair records (and self-check runs) use every stride-th query frame
    # below the localizer's floor, no-fix frames whose best verified candidate reaches
    # this n_kpm are fixes too (the product's fusion floor, ``FUSION_MIN_INLIERS``);
    # None: the localizer's answers as they are (the paper's mode, the build)
    fusion_floor: int | None = None
    _localizer: Localizer | None = None
    _weak_localizer: Localizer | None = None

    @classmethod
    def open(
        cls, bundle: MapBundle, traversals: Sequence[str], workers: int = 2, stride: int = 1
    ) -> Workspace:
        key = records_key(bundle, LocalizerConfig())
        return cls(bundle, bundle.records_dir / key, list(traversals), workers, stride)

    @property
    def localizer(self) -> Localizer:
        if self._localizer is None:
            self._localizer = Localizer.from_bundle(
                self.bundle, traversals=self.traversals, config=LocalizerConfig()
            )
        return self._localizer

    @property
    def key(self) -> str:
        return self.cache_dir.name

    @property
    def conditions(self) -> dict[str, str]:
        return traversal_conditions(self.bundle)

    def pair(self, query: str, db: str, stride: int | None = None) -> QueryRun:
        """The pair run of query against db alone: from the cache, else matched here;
        with ``fusion_floor``, its turned-down candidates from that floor as fixes."""
        stride = self.stride if stride is None else stride
        path = pair_path(self.cache_dir, self.bundle, query, db, stride)
        if path.is_file():
            run = QueryRun.load(path)
        else:
            run = pair_run(self.localizer, self.cache_dir, query, db, self.workers, stride)
        if self.fusion_floor is None or self.fusion_floor >= self.localizer_floor:
            return run
        return with_weak_fixes(run, self.weak(query, db, stride, run), self.fusion_floor)

    @property
    def localizer_floor(self) -> int:
        return LocalizerConfig().inlier_floor

    def weak(self, query: str, db: str, stride: int, run: QueryRun) -> WeakCandidates:
        """The candidates the localizer's floor turned down in a pair run (cached beside
        it; only the run's no-fix frames are matched again)."""
        assert self.fusion_floor is not None
        path = weak_path(self.cache_dir, self.bundle, query, db, stride)
        if path.is_file():
            cached = WeakCandidates.load(path)
            if cached.min_kpm <= self.fusion_floor:
                return cached
        if self._weak_localizer is None:
            self._weak_localizer = Localizer.from_bundle(
                self.bundle, traversals=self.traversals, config=LocalizerConfig(min_inliers=0)
            )
        weak = weak_candidates(self._weak_localizer, run, query, db, stride, self.workers,
                               self.fusion_floor)  # fmt: skip
        weak.save(path)
        return weak

    def pair_records(
        self, traversals: Sequence[str], progress: Progress | None = None, source: str = "pairs"
    ) -> ErrorRecords:
        """Cross-validation records among ``traversals``: every pair, or each frame's winner."""
        return collect_records(self.bundle, traversals, self.pair, source, progress)

    def pair_runs(self, query: str, database: Sequence[str], stride: int = 1) -> list[QueryRun]:
        """``query`` localized against each database traversal alone (cached)."""
        return [self.pair(query, m, stride) for m in database]

    def heldout_records(
        self,
        query: str,
        database: Sequence[str],
        classifier: ConditionClassifier | None,
        corrupt: Any = None,
        stride: int = 1,
        from_pairs: bool = False,
    ) -> ErrorRecords:
        """``query`` localized against ``database``; ``from_pairs`` builds that run from
        the (cached) pair runs of ``query`` against each database traversal instead of
        matching again (``crossval.winner_run``), as the winner records are built."""
        if from_pairs and corrupt is None:
            run = winner_run([self.pair(query, m, stride) for m in database])
        else:
            run = query_run(
                self.localizer, self.cache_dir, query, database, corrupt, self.workers, stride
            )
        est = None
        if classifier is not None:
            stats = condition_statistics(self.bundle, query, self.cache_dir)
            est = classifier.predict(stats[::stride])
        return run.to_records(self.conditions, est)


MIN_OWN_FIXES = 50


def fit_models(
    records: ErrorRecords,
    config: ErrorModelConfig,
    database: Sequence[str],
    fitted_at: str | None = None,
    pairs: ErrorRecords | None = None,
) -> dict[str, TraversalErrorModel]:
    """A model for every database traversal, also those that (almost) never win.

    ``pairs`` (every ordered pair's records, ``Workspace.pair_records(..., source="pairs")``)
    gives each model the map's between-pair offsets (``data["pair_offsets"]``), what the
    support flag widens a fix by when only its inliers say it is of another kind.

    With ``records="winners"`` a traversal that another one of its lane and condition
    always beats has few records of its own. It gets a model fitted on every
    traversal's winners instead (its ``data.borrowed`` says so): it is served only in
    the rare case it wins, and then it wins the way the others do.
    """
    config = resolved(config, records)  # one pair correlation for all, borrowed ones too
    ok = records.only_ok()
    keys = ok.db_traversal if config.fit_on == "db" else ok.query_traversal
    own = [t for t in database if int((keys == t).sum()) >= MIN_OWN_FIXES]
    if not own:
        own = [t for t in database if (keys == t).any()]
    models = fit_error_models(records, config, fitted_at=fitted_at, traversals=own)
    column = "db_traversal" if config.fit_on == "db" else "query_traversal"
    for t in database:
        if t in models:
            continue
        relabeled = replace(records, **{column: np.full(len(records), t)})
        model = fit_traversal(relabeled, t, config, fitted_at)
        model.data["borrowed"] = (
            f"fewer than {MIN_OWN_FIXES} fixes of its own: fitted on all traversals' records"
        )
        seen = np.concatenate([
            records.db_condition[records.db_traversal == t],
            records.query_condition[records.query_traversal == t],
        ])  # fmt: skip
        if seen.size:  # its own condition, not the majority of the borrowed records
            model.data["condition"] = str(seen[0])
        models[t] = model
    if pairs is not None:
        offsets = pair_offsets(pairs)
        for model in models.values():
            model.data["pair_offsets"] = offsets
    return models


#: seconds of consecutive fixes per bootstrap block: a held-out traversal's errors persist
#: (its offset against the map), so its intervals resample runs, not single fixes
BOOTSTRAP_BLOCK_S = 30.0


def calibration_figures(scores: CoverageScores, block: int = 1) -> dict[str, Any]:
    """Calibration figures of ``scores`` (in time order when ``block`` > 1: the
    intervals resample runs of ``block`` consecutive fixes)."""
    d = calibration_report(scores, block=block).to_dict()
    return {
        "bootstrap_block": d["bootstrap_block"],
        "ece": d["ece"],
        "ece_ci": d["ece_ci"],
        "ece_tie_aware": d["ece_tie_aware"],
        "ece_tie_aware_ci": d["ece_tie_aware_ci"],
        "coverage": {k: d["coverage"][k] for k in ("0.68", "0.95", "0.997") if k in d["coverage"]},
        "sharpness_m": d["sharpness"],
        "curve": {"levels": d["levels"], "observed": d["observed"]},
    }


def score(
    models: dict[str, TraversalErrorModel], records: ErrorRecords, kind: str, block: int = 1
) -> dict[str, Any]:
    """Calibration figures of ``records`` under ``models`` (:func:`calibration_figures`)."""
    return calibration_figures(score_records(models, records, kind=kind), block)


@dataclass(frozen=True)
class HeldoutRun:
    """One held-out traversal scored: its records (in frame order), the scores of each
    model kind as served (rows = its fixes, in order; extrapolated fixes widened) and
    the bootstrap block length. With ``support`` (fixes built from pair runs):
    ``unwidened`` holds the same scores without the widening."""

    records: ErrorRecords
    scores: dict[str, CoverageScores]
    block: int
    support: RunSupport | None = None
    unwidened: dict[str, CoverageScores] | None = None


def heldout_scores(
    ws: Workspace,
    queries: Sequence[str],
    database: Sequence[str],
    config: ErrorModelConfig,
    progress: Progress | None = None,
    query_stride: int = 1,
    from_pairs: bool = False,
) -> tuple[dict[str, TraversalErrorModel], dict[str, HeldoutRun]]:
    """Fit on ``database`` alone, score each query traversal localized against it
    (``from_pairs``: the query's run built from its cached pair runs, and each fix's
    support flag from the same runs, extrapolated fixes scored widened)."""
    fit_records = ws.pair_records(database, progress, config.records)
    models = fit_models(fit_records, config, database, fitted_at=_now(),
                        pairs=ws.pair_records(database, source="pairs"))  # fmt: skip
    clf = fit_condition_classifier(ws.bundle, database, ws.cache_dir)
    runs: dict[str, HeldoutRun] = {}
    kinds = [k for k in KINDS if k == "gaussian" or config.gmm]
    for q in queries:
        recs = ws.heldout_records(q, database, clf, stride=query_stride, from_pairs=from_pairs)
        times = ws.bundle.table(q).timestamp[:: max(query_stride, 1)][recs.ok]
        block = block_length(times, BOOTSTRAP_BLOCK_S)
        base = {k: score_records(models, recs, kind=k) for k in kinds}
        if not from_pairs:
            runs[q] = HeldoutRun(recs, base, block)
            continue
        sup = run_support(models, ws.pair_runs(q, database, query_stride), ws.conditions,
                          recs.query_condition.tolist())  # fmt: skip
        served = {k: served_scores(models, recs, base[k], sup, k) for k in kinds}
        runs[q] = HeldoutRun(recs, served, block, sup, base)
    return models, runs


def evaluate_heldout(
    ws: Workspace,
    queries: Sequence[str],
    database: Sequence[str],
    config: ErrorModelConfig,
    progress: Progress | None = None,
    query_stride: int = 1,
    from_pairs: bool = False,
    runs: dict[str, HeldoutRun] | None = None,
) -> dict[str, Any]:
    """The calibration report of each query (``runs`` from :func:`heldout_scores`, else
    computed here)."""
    if runs is None:
        _, runs = heldout_scores(ws, queries, database, config, progress, query_stride,
                                 from_pairs)  # fmt: skip
    out: dict[str, Any] = {}
    for q in queries:
        run = runs[q]
        out[q] = {
            "n": int(run.records.ok.sum()),
            "no_fix_rate": float(run.records.no_fix_rate),
            "condition": ws.bundle.info(q).condition,
        }
        out[q].update({k: calibration_figures(s, run.block) for k, s in run.scores.items()})
        if run.support is not None and run.unwidened is not None:
            out[q]["extrapolated_fraction"] = run.support.extrapolated_fraction
            out[q]["support"] = support_figures(run)
    return out


def support_figures(run: HeldoutRun) -> dict[str, Any]:
    """What the flag did to one held-out traversal: the figures without the widening,
    and the flagged fixes' median 95 % region radius with and without it."""
    assert run.support is not None and run.unwidened is not None
    flags = run.support.extrapolated
    out: dict[str, Any] = {"n_extrapolated": int(flags.sum())}
    for k, base in run.unwidened.items():
        d = calibration_report(base).to_dict()
        i95 = int(np.flatnonzero(np.isclose(base.levels, 0.95))[0])
        flagged = {}
        if flags.any():
            flagged = {
                "median_bound_95_m": float(np.median(run.scores[k].radius[flags, i95])),
                "median_bound_95_unwidened_m": float(np.median(base.radius[flags, i95])),
            }
        out[k] = {"without_widening": {"ece": d["ece"], "coverage": {
            c: d["coverage"][c] for c in ("0.68", "0.95", "0.997") if c in d["coverage"]},
            "sharpness_m": d["sharpness"]}, "flagged": flagged}  # fmt: skip
    return out


def write_calibration_artifacts(
    report: dict[str, Any], out_dir: Path, title: str
) -> dict[str, str]:
    """Reliability diagram PNG, Table-I markdown and the JSON report."""
    out_dir.mkdir(parents=True, exist_ok=True)
    kinds = [k for k in KINDS if all(k in r for r in report.values())]
    curves = {
        k.capitalize() if k == "gaussian" else "GMM": {
            f"{q} ({r['condition']})": (
                np.array(r[k]["curve"]["levels"]),
                np.array(r[k]["curve"]["observed"]),
            )
            for q, r in report.items()
        }
        for k in kinds
    }
    ece = {
        name: {c: report[c.split(" ")[0]][k]["ece"] for c in curves[name]}
        for name, k in zip(curves, kinds, strict=True)
    }
    png = reliability_diagram(curves, out_dir / "reliability.png", title=title, ece=ece)
    rows = {}
    for name, k in zip(curves, kinds, strict=True):
        rows[name] = {report[q]["condition"] + f" ({q})": report[q][k]["ece"] for q in report}
        rows[name + " (tie-aware)"] = {
            report[q]["condition"] + f" ({q})": report[q][k]["ece_tie_aware"] for q in report
        }
    md = ece_table_markdown(rows)
    (out_dir / "calibration.md").write_text(md + "\n")
    atomic_write_json(out_dir / "calibration.json", report)
    return {"png": str(png), "markdown": str(out_dir / "calibration.md")}


# -- building a version -------------------------------------------------------------------
def cross_validate(
    ws: Workspace,
    database: Sequence[str],
    cluster: BatchCluster,
    progress: Progress | None = None,
    chunk_rows: int = PAIR_CHUNK_ROWS,
) -> dict[str, int]:
    """Every pair run among ``database`` and their condition statistics, on disk.

    Only what is not cached runs, as tasks on ``cluster`` (``app/pipeline/pairs.py``).
    """
    pairs = [(q, m) for q in database for m in database if q != m]
    extra = condition_tasks(ws.bundle, database, ws.cache_dir)
    return compute_pairs(cluster, ws.bundle, pairs, ws.cache_dir, ws.key, stride=ws.stride,
                         progress=progress, extra=extra, chunk_rows=chunk_rows)  # fmt: skip


def build_error_models(
    bundle_root: Path,
    config: ErrorModelConfig | None = None,
    progress: Progress | None = None,
    self_check: bool = True,
    make_current: bool = True,
    pair_stride: int = 1,
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    cluster: BatchCluster | None = None,
    pair_chunk: int = PAIR_CHUNK_ROWS,
) -> dict[str, Any]:
    """Cross-validate, fit, self-check and commit a new error-model version.

    ``pair_stride`` > 1 records every stride-th frame of each query traversal (for
    long traversals; the self-check then uses the same stride). The pair runs are
    computed as tasks on ``cluster``, or on the Dask ``scheduler`` given, or on an
    embedded LocalCluster of ``n_workers`` (default: one per core). The version is
    fitted on, and published with, the map version of the bundle's database
    traversals (``app/storage/map_versions.py``).
    """
    bundle = open_bundle(bundle_root, require=("features", "index"))
    store = ErrorModelStore(bundle.error_models_dir)
    with store.writer_lock():
        if cluster is None:
            with batch_cluster(scheduler, n_workers) as own:
                return commit_models(bundle, config, progress, self_check, make_current,
                                     pair_stride, own, pair_chunk)  # fmt: skip
        return commit_models(bundle, config, progress, self_check, make_current, pair_stride,
                             cluster, pair_chunk)  # fmt: skip


def commit_models(
    bundle: MapBundle,
    config: ErrorModelConfig | None,
    progress: Progress | None,
    self_check: bool,
    make_current: bool,
    pair_stride: int,
    cluster: BatchCluster,
    pair_chunk: int = PAIR_CHUNK_ROWS,
    change: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """:func:`build_error_models` for a caller that holds the store's writer lock (an
    add or retire runs its map change and this under one lock). ``change`` says what
    the new map version changed, for its record."""
    t0 = time.perf_counter()
    database = bundle.traversal_names("database")
    if len(database) < 2:
        raise ValueError("error models need at least two database traversals")
    config = config or ErrorModelConfig()
    store = ErrorModelStore(bundle.error_models_dir)
    store.clean_staging()
    ws = Workspace.open(bundle, database, stride=pair_stride)
    batch = cross_validate(ws, database, cluster, progress, pair_chunk)
    records = ws.pair_records(database, None, config.records)
    models = fit_models(records, config, database, fitted_at=_now(),
                        pairs=ws.pair_records(database, source="pairs"))  # fmt: skip
    clf = fit_condition_classifier(bundle, database, ws.cache_dir)
    check = _self_check(ws, database, config) if self_check and len(database) >= 3 else {}
    version, staging = store.stage()
    for t, m in models.items():
        (staging / f"{t}.json").write_text(m.to_json())
    atomic_write_json(staging / "condition.json", clf.to_dict())
    if check:
        write_calibration_artifacts(
            check, staging, title=f"{bundle.manifest.name}: leave one traversal out"
        )
    map_version = record_map_version(bundle, _served_map_version(store), change)
    meta = _meta(bundle, ws, records, models, config, check, time.perf_counter() - t0)
    meta.update(map_version=map_version.version, batch=batch)
    store.commit(
        version,
        staging,
        meta,
        validate=lambda p: _validate(store, p.name),
        make_current=make_current,
    )
    return {"version": version, **meta}


def _served_map_version(store: ErrorModelStore) -> str | None:
    current = store.current()
    return store.meta(current).get("map_version") if current else None


def _self_check(ws: Workspace, database: Sequence[str], config: ErrorModelConfig) -> dict[str, Any]:
    """Leave one database traversal out at a time: the version's calibration summary.

    The held-out traversal's fixes come from its pair runs against the rest, already
    computed for the fit (no matching again; the winner among per-traversal runs, as
    in the winner records).
    """
    out: dict[str, Any] = {}
    for held in database:
        rest = [t for t in database if t != held]
        out.update(
            evaluate_heldout(ws, [held], rest, config, query_stride=ws.stride, from_pairs=True)
        )
    return out


def _validate(store: ErrorModelStore, version: str) -> None:
    em = ErrorModelSet.load(store, version)
    for t, model in em.models.items():
        lo = int(model.binning.lower[0])
        for kind in KINDS:
            if kind == "gmm" and model.gmm is None:
                continue
            u = model.predict(max(lo, 30), 0.3, kind=kind, radius=5.0)
            if not np.all(np.isfinite(u.covariance)) or np.linalg.eigvalsh(u.covariance).min() <= 0:
                raise ValueError(f"version {version}: traversal {t} gives an unusable covariance")


def _meta(
    bundle: MapBundle,
    ws: Workspace,
    records: ErrorRecords,
    models: dict[str, TraversalErrorModel],
    config: ErrorModelConfig,
    check: dict[str, Any],
    seconds: float,
) -> dict[str, Any]:
    summary = {
        q: {
            "condition": r["condition"],
            "n": r["n"],
            "extrapolated_fraction": r.get("extrapolated_fraction", 0.0),
            **{
                k: {
                    "ece": r[k]["ece"],
                    "ece_tie_aware": r[k]["ece_tie_aware"],
                    "coverage": r[k]["coverage"],
                }
                for k in KINDS
                if k in r
            },
        }
        for q, r in check.items()
    }
    return {
        "created_at": _now(),
        "bundle": bundle.manifest.name,
        "traversals": sorted(models),
        "records_key": ws.cache_dir.name,
        "n_records": len(records),
        "n_fixed_records": int(records.ok.sum()),
        "pair_stride": ws.stride,
        "config": config.to_dict(),
        # the fitted one (config's None = estimated from the records)
        "pair_correlation": next(iter(models.values())).config.pair_correlation,
        "build_seconds": round(seconds, 1),
        "calibration": {
            "method": "leave one database traversal out",
            "per_traversal": summary,
            "warnings": self_check_warnings(summary),
        },
        "reliability_png": "reliability.png" if check else None,
    }


#: a self-check fold with more of its fixes flagged extrapolated than this is warned about
EXTRAPOLATED_WARNING = 0.5


def self_check_warnings(per_traversal: dict[str, Any]) -> list[dict[str, Any]]:
    """The self-check folds whose coverage left its band (``coverage_warnings``).

    An overconfident fold means fixes like that traversal's get regions too small; on
    the maps measured here the cause was a pair kind the rest of the map does not hold
    (no other traversal of its lane and condition; docs/error_models.md, "Nine folds
    instead of three"). A map that adds such a traversal removes it."""
    out = []
    for t, fold in per_traversal.items():
        share = float(fold.get("extrapolated_fraction", 0.0))
        if share > EXTRAPOLATED_WARNING:
            out.append({
                "traversal": t, "condition": fold["condition"], "model": "support",
                "level": None, "observed": share, "band": [0.0, EXTRAPOLATED_WARNING],
                "verdict": "extrapolated",
                "message": (
                    f"{t} held out: {100 * share:.0f} % of its fixes flagged extrapolated "
                    "(the other conditions' best fixes disagree with the winner): the rest "
                    "of the map holds no traversal of its kind; its fixes are served widened"
                ),
            })  # fmt: skip
        for kind in KINDS:
            if kind not in fold:
                continue
            for w in coverage_warnings(fold[kind]["coverage"]):
                lo, hi = w.band
                out.append({
                    "traversal": t, "condition": fold["condition"], "model": kind, **w.to_dict(),
                    "message": (
                        f"{t} held out ({kind}): {w.verdict} at {w.level:g}, {w.observed:.3f} "
                        f"of its fixes inside the {w.level:g} region (band {lo:g}-{hi:g})"
                    ),
                })  # fmt: skip
    return out


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
