"""Retrieval evaluation: hold traversals out as queries, localise them against the rest.

Each image of a query traversal is localised from its *stored* features (nothing is
extracted again) against the database: the bundle's role=="database" traversals
minus the queries (or every other traversal when that leaves none).

Place distance
--------------
The place of a map image is the index of the nearest position on the query's own
track; the place error of an answer is |that index - the query's index|. On Gardens
Point every traversal shares one position per image index, so this is exactly the
index distance |i_map - i_query|.

The answer to a query is its top-1 after verification (the candidate with the most
inliers), as in the paper's location prediction, whether or not it clears the
serving floor ``min_inliers``; a query with no verified candidate at all is a miss
at every tolerance. How many answers the floor would turn into ``no_fix`` is
reported under ``n_kpm["below_min_inliers"]``.

Output, per query traversal::

    {"n": queries evaluated,
     "recall_places": {"0"|"1"|"2"|"5": fraction with place error <= k},
     "recall_m": {"5"|"10"|"25": fraction with position error <= d metres},
     "n_kpm": {"right": stats, "wrong": stats, "right_within_places": 2,
               "min_inliers": floor, "below_min_inliers": count,
               "right_below_min_inliers": count},
     "timings_ms": {stage: median ms}}

where stats = {"count", "min", "p5", "median", "p95", "max"} of the answers' n_kpm
and "right" means place error <= 2.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.types import LocalizationResult, VerifiedCandidate
from app.services.localizer import Localizer, LocalizerConfig
from app.storage.bundle import MapBundle, open_bundle

PLACE_TOLERANCES = (0, 1, 2, 5)
METRE_TOLERANCES = (5, 10, 25)
RIGHT_WITHIN_PLACES = 2


def database_for(bundle: MapBundle, queries: Sequence[str]) -> list[str]:
    """Database traversals for held-out ``queries``."""
    unknown = [q for q in queries if q not in bundle.traversal_names()]
    if unknown or not queries:
        raise KeyError(f"query traversals {unknown or queries} not in {bundle.traversal_names()}")
    db = [t for t in bundle.traversal_names("database") if t not in queries]
    db = db or [t for t in bundle.traversal_names() if t not in queries]
    if not db:
        raise ValueError("no database traversal left once the queries are held out")
    return db


def place_errors(query_xy: np.ndarray, query_rows: np.ndarray, answer_xy: np.ndarray) -> np.ndarray:
    """|nearest query-track index of each answer - the query's own index|, (m,).

    Parameters
    ----------
    query_xy : (N, 2)
        The query traversal's track (its places, in order).
    query_rows : (m,)
        Index of each evaluated query on that track.
    answer_xy : (m, 2)
        Position of each answer (NaN rows: no fix -> error inf).
    """
    d2 = ((answer_xy[:, None, :] - query_xy[None, :, :]) ** 2).sum(-1)  # (m, N)
    nearest = np.argmin(np.where(np.isnan(d2), np.inf, d2), axis=1)
    err = np.abs(nearest - query_rows).astype(np.float64)
    err[np.isnan(answer_xy).any(axis=1)] = np.inf
    return err


def _stats(values: Sequence[int]) -> dict[str, float | int | None]:
    if not values:
        return {"count": 0, "min": None, "p5": None, "median": None, "p95": None, "max": None}
    v = np.asarray(values, np.float64)
    q = np.percentile(v, [5, 50, 95])
    return {"count": len(v), "min": int(v.min()), "p5": float(q[0]), "median": float(q[1]),
            "p95": float(q[2]), "max": int(v.max())}  # fmt: skip


def _answer(r: LocalizationResult) -> VerifiedCandidate | None:
    return r.winner or (r.candidates[0] if r.candidates else None)


def summarize(
    results: Sequence[LocalizationResult],
    query_xy: np.ndarray,
    rows: np.ndarray,
    min_inliers: int | None = None,
) -> dict[str, Any]:
    """Recall at place and metre tolerances, n_kpm distributions, median timings."""
    answers = [_answer(r) for r in results]
    ans = np.array(
        [[a.pose.x, a.pose.y] if a else [np.nan, np.nan] for a in answers], np.float64
    ).reshape(-1, 2)
    perr = place_errors(query_xy, rows, ans)
    merr = np.linalg.norm(ans - query_xy[rows], axis=1)
    merr = np.where(np.isnan(merr), np.inf, merr)
    right = perr <= RIGHT_WITHIN_PLACES
    kpm = [a.n_kpm if a else None for a in answers]
    stages = sorted({k for r in results for k in r.timings_ms})
    return {
        "n": len(results),
        "recall_places": {str(k): float(np.mean(perr <= k)) for k in PLACE_TOLERANCES},
        "recall_m": {str(d): float(np.mean(merr <= d)) for d in METRE_TOLERANCES},
        "n_kpm": {
            "right": _stats([k for k, ok in zip(kpm, right, strict=True) if k is not None and ok]),
            "wrong": _stats(
                [k for k, ok in zip(kpm, right, strict=True) if k is not None and not ok]
            ),
            "right_within_places": RIGHT_WITHIN_PLACES,
            "min_inliers": min_inliers,
            "below_min_inliers": sum(r.status == "no_fix" for r in results),
            "right_below_min_inliers": int(
                sum(r.status == "no_fix" and ok for r, ok in zip(results, right, strict=True))
            ),
        },
        "timings_ms": {
            s: float(np.median([r.timings_ms.get(s, 0.0) for r in results])) for s in stages
        },
    }


def localize_traversal(
    localizer: Localizer, bundle: MapBundle, query: str, database: Sequence[str]
) -> list[LocalizationResult]:
    """Localise every stored image of ``query`` against ``database`` (table order)."""
    with bundle.feature_store(query) as store:
        return [
            localizer.localize_features(f.keypoints, f.descriptors, f.image_size, database,
                                        global_descriptor=localizer.stored_global(query, image_id))
            for image_id, f in store.iter()
        ]  # fmt: skip


def evaluate_retrieval(
    bundle_root: str | Path,
    queries: Sequence[str],
    mode: str = "per-traversal",
    n: int = 3,
    *,
    config: LocalizerConfig | None = None,
    localizer: Localizer | None = None,
) -> dict[str, dict[str, Any]]:
    """Evaluate top-1-after-verification localisation of held-out query traversals.

    Parameters
    ----------
    bundle_root
        A built bundle (features and index stages).
    queries
        Traversals held out of the database and localised image by image.
    mode, n
        Retrieval mode ("per-traversal" | "pooled") and candidates per traversal;
        they override ``config``.
    localizer
        Reuse a loaded localizer (its traversals must include the database).

    Returns
    -------
    dict
        ``{query traversal: report}``, see the module docstring.
    """
    bundle = open_bundle(bundle_root, require=("features", "index"))
    database = database_for(bundle, queries)
    if localizer is None:
        cfg = config or LocalizerConfig()
        cfg = LocalizerConfig(**{**_fields(cfg), "mode": mode, "top_n": n})
        localizer = Localizer.from_bundle(bundle, traversals=database, config=cfg)
    report: dict[str, dict[str, Any]] = {}
    for q in queries:
        results = localize_traversal(localizer, bundle, q, database)
        table = bundle.table(q)
        report[q] = summarize(results, table.positions, np.arange(len(table)),
                             localizer.config.inlier_floor)  # fmt: skip
    return report


def _fields(cfg: LocalizerConfig) -> dict[str, Any]:
    return {name: getattr(cfg, name) for name in cfg.__dataclass_fields__}
