"""The finite-map reference: the same fitting procedure on maps redrawn from the population.

The floor (``app/domain/calibration/floor.py``) is what a model that *knows* the offset
population scores. A map of nine traversals does not know it: its models are fitted on
the offsets its own traversals happened to draw. The reference asks what our fitting
procedure scores on drives like the fleet's when the map's traversals are redrawn from
the same population, holding everything else as observed:

1. Every traversal t (map and held-out drives) gets an ego-frame offset b_t, the least
   squares solution of "median error of pair (q, m) = b_m - b_q" over every pair of the
   map's pair runs and of the drives' runs (a traversal's lane and map misalignment
   enter every pair it is in; ``traversal_offsets``).
2. The offsets are split into lane clusters (two lateral clusters when they are
   separated, ``lane_clusters``) and deviations from the cluster mean; the deviations'
   covariance Sigma is the population of what a traversal draws within its lane.
3. A draw gives every traversal a new deviation ~ N(0, Sigma) (parametric), shifts
   every record by the change of b_m - b_q (fit records and the drives' records alike:
   which traversal won, n_kpm, conditions and the residual scatter stay as observed),
   refits the models with the same configuration and scores the drives.

The distribution of the pooled ECE over draws (per condition and over all drives, per
model kind) is reported; its 80th percentile is ``reference_ece_p80``. Cached beside
the pair runs (a draw refits every model: seconds each on the 700-frame fleet).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.calibration.fleet import pooled_scores
from app.domain.calibration.metrics import expected_calibration_error
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.records import ErrorRecords
from app.evaluation.fleet import drive_groups
from app.pipeline.modelbuild import HeldoutRun, Workspace, fit_models
from app.storage.atomic import atomic_write_json

log = logging.getLogger("credloc.reference")
MIN_PAIR_FIXES = 20
REFERENCE_VERSION = 1


def pair_medians(records: ErrorRecords) -> dict[tuple[str, str], tuple[npt.NDArray, int]]:
    """(query, db) -> (median ego error, fixes) of every pair with enough fixes."""
    ok = records.only_ok()
    out = {}
    keys = np.char.add(np.char.add(ok.query_traversal, "\x00"), ok.db_traversal)
    for k in np.unique(keys):
        rows = keys == k
        if rows.sum() >= MIN_PAIR_FIXES:
            q, m = str(k).split("\x00")
            out[(q, m)] = (np.median(ok.err_ego[rows], axis=0), int(rows.sum()))
    return out


def traversal_offsets(
    medians: Mapping[tuple[str, str], tuple[npt.NDArray, int]],
) -> dict[str, npt.NDArray[np.float64]]:
    """b_t (2,) per traversal from pair medians d_qm = b_m - b_q, weighted by sqrt(fixes),
    with sum(b) = 0 (only differences are observed)."""
    names = sorted({t for pair in medians for t in pair})
    if not names:
        return {}
    col = {t: i for i, t in enumerate(names)}
    rows, rhs, w = [], [], []
    for (q, m), (d, n) in medians.items():
        r = np.zeros(len(names))
        r[col[m]], r[col[q]] = 1.0, -1.0
        rows.append(r)
        rhs.append(d)
        w.append(np.sqrt(n))
    A = np.vstack([np.asarray(rows) * np.asarray(w)[:, None], np.ones((1, len(names)))])
    B = np.vstack([np.asarray(rhs) * np.asarray(w)[:, None], np.zeros((1, 2))])
    sol, *_ = np.linalg.lstsq(A, B, rcond=None)
    return {t: sol[col[t]] for t in names}


def lane_clusters(offsets: Mapping[str, npt.NDArray]) -> dict[str, int]:
    """Two clusters of the lateral offsets (1-D 2-means) when their gap exceeds four
    within-cluster standard deviations, else one: the lanes, which a redraw keeps."""
    names = list(offsets)
    if len(names) < 4:
        return dict.fromkeys(names, 0)
    lat = np.array([offsets[t][1] for t in names])
    order = np.argsort(lat)
    best, split = np.inf, None
    for k in range(1, len(lat)):
        a, b = lat[order[:k]], lat[order[k:]]
        cost = a.var() * a.size + b.var() * b.size
        if cost < best:
            best, split = cost, k
    if split is None:
        return dict.fromkeys(names, 0)
    a, b = lat[order[:split]], lat[order[split:]]
    within = np.sqrt(best / max(len(lat) - 2, 1))
    if b.min() - a.max() <= 4.0 * max(within, 1e-6):
        return dict.fromkeys(names, 0)
    low = set(order[:split].tolist())
    return {t: 0 if i in low else 1 for i, t in enumerate(names)}


def deviations(offsets: Mapping[str, npt.NDArray]) -> dict[str, npt.NDArray[np.float64]]:
    """Each traversal's offset minus its lane cluster's mean."""
    lane = lane_clusters(offsets)
    means = {
        k: np.mean([offsets[t] for t in offsets if lane[t] == k], axis=0)
        for k in set(lane.values())
    }
    return {t: np.asarray(offsets[t] - means[lane[t]]) for t in offsets}


def shifted(records: ErrorRecords, change: Mapping[str, npt.NDArray]) -> ErrorRecords:
    """Records with every error moved by change[db] - change[query] (missing: 0)."""
    zero = np.zeros(2)
    moves = np.array([
        change.get(str(m), zero) - change.get(str(q), zero)
        for m, q in zip(records.db_traversal, records.query_traversal, strict=True)
    ]).reshape(-1, 2)  # fmt: skip
    err = np.where(records.ok[:, None], records.err_ego + moves, records.err_ego)
    return replace(records, err_ego=err)


def finite_map_reference(
    ws: Workspace,
    runs: Mapping[str, HeldoutRun],
    database: Sequence[str],
    config: ErrorModelConfig,
    conditions: Mapping[str, str],
    draws: int,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{group: {kind: {"p10", "median", "p80", "p90", "draws"}}}`` of the pooled ECE of
    the drives in ``runs`` under models refitted on ``draws`` redrawn maps (cached)."""
    key = _key(ws, runs, database, config, draws, seed)
    path = ws.cache_dir / f"reference__{key}.json"
    if path.is_file():
        return dict(json.loads(path.read_text())["reference"])
    fit_records = ws.pair_records(database, source=config.records)
    all_pairs = ws.pair_records(database, source="pairs")
    drive_records = {q: r.records for q, r in runs.items()}
    medians = pair_medians(ErrorRecords.concat([all_pairs, *drive_records.values()]))
    dev = deviations(traversal_offsets(medians))
    names = sorted(dev)
    # too few pairs to see a population (tiny maps): nothing to redraw, every draw alike
    sigma = np.cov(np.array([dev[t] for t in names]).T) if len(names) > 2 else np.zeros((2, 2))
    groups = drive_groups(conditions)
    kinds = next(iter(runs.values())).scores.keys()
    eces: dict[str, dict[str, list[float]]] = {g: {k: [] for k in kinds} for g in groups}
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(sigma + 1e-12 * np.eye(2))
    for d in range(draws):
        change = {t: chol @ rng.normal(size=2) - dev[t] for t in names}
        models = fit_models(shifted(fit_records, change), config, database)
        moved = {q: shifted(r, change) for q, r in drive_records.items()}
        for kind in kinds:
            scores = {q: score_records(models, moved[q], kind=kind) for q in moved}
            for g, qs in groups.items():
                eces[g][kind].append(
                    expected_calibration_error(pooled_scores([scores[q] for q in qs]))
                )
        if (d + 1) % 10 == 0:
            log.info("finite-map reference: %d / %d draws", d + 1, draws)
    out = {g: {k: _quantiles(v) for k, v in by.items()} for g, by in eces.items()}
    meta = {"sigma_m2": sigma.tolist(), "traversals": len(names), "pairs": len(medians)}
    for by in out.values():
        for figs in by.values():
            figs["population"] = meta
    atomic_write_json(path, {"version": REFERENCE_VERSION, "reference": out})
    return out


def _quantiles(values: Sequence[float]) -> dict[str, Any]:
    v = np.asarray(values)
    p10, med, p80, p90 = np.quantile(v, [0.1, 0.5, 0.8, 0.9])
    return {"p10": float(p10), "median": float(med), "p80": float(p80), "p90": float(p90),
            "draws": int(v.size)}  # fmt: skip


def _key(
    ws: Workspace,
    runs: Mapping[str, HeldoutRun],
    database: Sequence[str],
    config: ErrorModelConfig,
    draws: int,
    seed: int,
) -> str:
    payload = {"v": REFERENCE_VERSION, "db": sorted(database), "queries": sorted(runs),
               "config": config.to_dict(), "draws": draws, "seed": seed}  # fmt: skip
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]
