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
the pair runs in chunks of ``CHUNK`` draws (a draw refits every model: seconds each on
the 700-frame fleet), each draw seeded by (seed, its number): a rerun or a larger N
computes only the chunks it lacks, and two processes can share one run.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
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
REFERENCE_VERSION = 2
CHUNK = 10  # draws per cache file: a killed run loses at most this many


def pair_medians(records: ErrorRecords) -> dict[tuple[str, str], tuple[npt.NDArray, int]]:
    """(query, db) -> (median ego error, fixes) of every pair with enough fixes."""
    ok = records.only_ok()
    out = {}
    # "|" cannot occur in a traversal name; numpy strips a trailing "\x00" from strings
    keys = np.char.add(np.char.add(ok.query_traversal, "|"), ok.db_traversal)
    for k in np.unique(keys):
        rows = keys == k
        if rows.sum() >= MIN_PAIR_FIXES:
            q, m = str(k).split("|")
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
    reverse: bool = False,
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{group: {kind: {"p10", "median", "p80", "p90", "draws"}}}`` of the pooled ECE of
    the drives in ``runs`` under models refitted on ``draws`` redrawn maps (cached)."""
    key = _key(ws, runs, database, config, seed)
    fit_records = ws.pair_records(database, source=config.records)
    all_pairs = ws.pair_records(database, source="pairs")
    drive_records = {q: r.records for q, r in runs.items()}
    medians = pair_medians(ErrorRecords.concat([all_pairs, *drive_records.values()]))
    dev = deviations(traversal_offsets(medians))
    names = sorted(dev)
    # too few pairs to see a population (tiny maps): nothing to redraw, every draw alike
    sigma = np.cov(np.array([dev[t] for t in names]).T) if len(names) > 2 else np.zeros((2, 2))
    chol = np.linalg.cholesky(sigma + 1e-12 * np.eye(2))
    groups = drive_groups(conditions)
    kinds = list(next(iter(runs.values())).scores.keys())

    def one_draw(d: int) -> dict[str, dict[str, float]]:
        rng = np.random.default_rng([seed, d])  # draw d is the same in any run
        change = {t: chol @ rng.normal(size=2) - dev[t] for t in names}
        models = fit_models(shifted(fit_records, change), config, database)
        moved = {q: shifted(r, change) for q, r in drive_records.items()}
        out: dict[str, dict[str, float]] = {g: {} for g in groups}
        for kind in kinds:
            scores = {q: score_records(models, moved[q], kind=kind) for q in moved}
            for g, qs in groups.items():
                out[g][kind] = expected_calibration_error(pooled_scores([scores[q] for q in qs]))
        return out

    chunks = [_chunk(ws.cache_dir, key, c, draws, one_draw) for c in _chunk_order(draws, reverse)]
    per_draw = [d for chunk in sorted(chunks, key=lambda c: c[0]) for d in chunk[1]]
    out = {g: {k: _quantiles([d[g][k] for d in per_draw]) for k in kinds} for g in groups}
    meta = {"sigma_m2": sigma.tolist(), "traversals": len(names), "pairs": len(medians)}
    for by in out.values():
        for figs in by.values():
            figs["population"] = meta
    return out


def _chunk_order(draws: int, reverse: bool) -> list[int]:
    """Chunk numbers to compute; ``reverse`` walks them from the end, so a second process
    can share the work (each reads the chunks the other has written)."""
    order = list(range(-(-draws // CHUNK)))
    return order[::-1] if reverse else order


def _chunk(
    cache: Path,
    key: str,
    c: int,
    draws: int,
    one_draw: Callable[[int], dict[str, dict[str, float]]],
) -> tuple[int, list[dict[str, dict[str, float]]]]:
    """Draws c*CHUNK up to min((c+1)*CHUNK, draws): those cached, the rest computed."""
    path = cache / f"reference__{key}__{c:04d}.json"
    start, stop = c * CHUNK, min((c + 1) * CHUNK, draws)
    have = list(json.loads(path.read_text())["draws"]) if path.is_file() else []
    if start + len(have) >= stop:
        return c, have[: stop - start]
    values = have + [one_draw(d) for d in range(start + len(have), stop)]
    atomic_write_json(path, {"version": REFERENCE_VERSION, "draws": values})
    log.info("finite-map reference: draws %d-%d of %d done", start, stop - 1, draws)
    return c, values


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
    seed: int,
) -> str:
    payload = {"v": REFERENCE_VERSION, "db": sorted(database), "queries": sorted(runs),
               "config": config.to_dict(), "seed": seed}  # fmt: skip
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]
