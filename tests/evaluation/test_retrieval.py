"""Retrieval evaluation: the place metric, the report format, and Gardens Point floors.

The real-data acceptance test holds each Gardens Point traversal out in turn: its
role becomes "query" (so the VLAD vocabulary and PCA are learned from the other two
only), the map is rebuilt (features are reused, only the index stage reruns) and
every held-out image is localised from its stored features against the other two.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from app.domain.types import LocalizationResult, Pose2, VerifiedCandidate
from app.evaluation.retrieval import evaluate_retrieval, place_errors, summarize
from app.services.localizer import DEFAULT_MIN_INLIERS, Localizer
from app.storage.bundle import open_bundle

# Floors from the issue (top-1 after verification within +-2 places, per-traversal).
FLOORS = {"day_left": 0.95, "day_right": 0.95, "night_right": 0.92}


def test_place_error_is_the_index_distance_on_a_shared_track() -> None:
    track = np.c_[np.arange(10) * 2.5, np.zeros(10)]
    answers = track[[3, 3, 9]]
    np.testing.assert_array_equal(place_errors(track, np.array([3, 5, 0]), answers), [0, 2, 9])


def test_place_error_uses_the_nearest_track_position() -> None:
    track = np.c_[np.arange(10) * 2.0, np.zeros(10)]
    answers = np.array([[6.9, 1.5], [np.nan, np.nan]])  # off the track, nearest is index 3
    err = place_errors(track, np.array([5, 5]), answers)
    assert err[0] == 2 and np.isinf(err[1])


def _result(index: int | None, n_kpm: int) -> LocalizationResult:
    cand = VerifiedCandidate("db", index or 0, f"i{index}", Pose2(float(index or 0), 0.0, 0.0),
                             n_kpm + 5, n_kpm, 0.5)  # fmt: skip
    timings = {"retrieve": 1.0, "match": 2.0, "verify": 3.0, "total": 6.0}
    if index is None:
        return LocalizationResult("no_fix", None, (cand,), timings, "low")
    return LocalizationResult("ok", cand, (cand,), timings)


def test_report_has_exactly_the_documented_fields() -> None:
    track = np.c_[np.arange(6, dtype=float), np.zeros(6)]
    # answers: right, right, 3 places off, and a no-fix whose top-1 is 3 places off
    results = [_result(0, 90), _result(1, 80), _result(5, 30), _result(None, 10)]
    rep = summarize(results, track, np.arange(4), min_inliers=28)
    json.dumps(rep)
    assert set(rep) == {"n", "recall_places", "recall_m", "n_kpm", "timings_ms"}
    assert rep["n"] == 4
    assert set(rep["recall_places"]) == {"0", "1", "2", "5"}
    assert set(rep["recall_m"]) == {"5", "10", "25"}
    assert rep["recall_places"] == {"0": 0.5, "1": 0.5, "2": 0.5, "5": 1.0}
    assert rep["recall_m"]["5"] == 1.0
    kpm = rep["n_kpm"]
    assert kpm["right"]["count"] == 2 and kpm["right"]["median"] == 85
    assert kpm["wrong"]["count"] == 2 and kpm["wrong"]["min"] == 10
    assert kpm["below_min_inliers"] == 1 and kpm["min_inliers"] == 28
    assert kpm["right_below_min_inliers"] == 0
    assert rep["timings_ms"]["total"] == 6.0


def test_a_query_without_candidates_is_a_miss() -> None:
    empty = LocalizationResult("no_fix", None, (), {"total": 1.0}, "no keypoints")
    rep = summarize([empty], np.zeros((1, 2)), np.arange(1))
    assert rep["recall_places"]["5"] == 0.0 and rep["n_kpm"]["right"]["count"] == 0


# -- Gardens Point ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def gp_built(gardens_point_features: Path) -> Path:
    """All of Gardens Point with features extracted once (xfeat-1024), session-wide."""
    return gardens_point_features


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.parametrize("query", list(FLOORS))
def test_gardens_point_recall_floors(
    gardens_point_held_out: Callable[[str], Path], query: str
) -> None:
    root = gardens_point_held_out(query)
    vocab_meta = json.loads((root / "vocabulary" / "vocabulary.json").read_text())
    assert query not in vocab_meta["trained_on"]
    per = evaluate_retrieval(root, [query], mode="per-traversal", n=3)[query]
    pooled = evaluate_retrieval(root, [query], mode="pooled", n=3)[query]
    print(f"\n{query}: per-traversal {json.dumps(per['recall_places'])} "
          f"pooled {json.dumps(pooled['recall_places'])} n_kpm {json.dumps(per['n_kpm'])}")  # fmt: skip
    assert per["n"] == 120
    assert per["recall_places"]["2"] >= FLOORS[query]
    assert pooled["recall_places"]["2"] >= FLOORS[query] - 0.10  # reported, loosely bounded


@pytest.mark.realdata
@pytest.mark.slow
def test_storage_per_image_on_real_images(gp_built: Path) -> None:
    bundle = open_bundle(gp_built, require=("features", "index"))
    names = bundle.traversal_names()
    n = sum(len(bundle.table(t)) for t in names)
    files = [p for t in names for p in bundle.features_dir(t).rglob("*") if p.is_file()]
    features = sum(p.stat().st_size for p in files) / n
    globals_ = sum(bundle.global_path(t).stat().st_size for t in names) / n
    print(f"\nbytes per image: features {features:.0f}, global.npy {globals_:.0f}")
    assert features <= 150_000
    assert globals_ <= 2048


@pytest.mark.realdata
@pytest.mark.slow
def test_min_inliers_default_is_above_chance_inliers(gp_built: Path) -> None:
    """Unrelated pairs (another traversal, >= 20 places apart) rarely reach the floor.

    The full measurement (all 72,000 such ordered pairs, 9,862 with enough putative
    matches to be verified) gave median 11, p95 17, p99 21, p99.5 22, max 31 inliers
    (0.32 % at or above the default floor of 24); this seeded sample of it must stay
    under 1 % at or above DEFAULT_MIN_INLIERS.
    """
    bundle = open_bundle(gp_built, require=("features", "index"))
    loc = Localizer.from_bundle(bundle, traversals=bundle.traversal_names())
    rng = np.random.default_rng(0)
    inliers: list[int] = []
    for q in bundle.traversal_names():
        for d in bundle.traversal_names():
            if d == q:
                continue
            for i in rng.choice(120, 40, replace=False):
                far = np.flatnonzero(np.abs(np.arange(120) - i) >= 20)
                inliers += chance_inliers(loc, q, int(i), d, rng.choice(far, 15, replace=False))
    v = np.asarray(inliers)
    print(f"\nchance inliers: {len(v)} verified pairs, median {np.median(v):.0f}, "
          f"p95 {np.percentile(v, 95):.0f}, p99 {np.percentile(v, 99):.0f}, max {v.max()}")  # fmt: skip
    assert len(v) >= 300
    assert np.median(v) <= 16
    assert np.mean(v >= DEFAULT_MIN_INLIERS) <= 0.01


def chance_inliers(loc: Localizer, q: str, i: int, d: str, rows: np.ndarray) -> list[int]:
    """Inliers of the query image (q, i) against map rows of d, as the localizer verifies."""
    query = loc.stored_features(q, str(loc.tables[q].image_id[i]))
    cands = [loc.map_features(d, int(r)) for r in rows]
    matches = loc.matcher.match_each(
        torch.from_numpy(query.descriptors.astype(np.float32)),
        [torch.from_numpy(c.descriptors) for c in cands],
    )
    return [
        loc.verifier.verify(query.keypoints[m.query_idx], c.keypoints[m.map_idx]).n_inliers
        for c, m in zip(cands, matches, strict=True)
        if len(m) >= loc.config.min_putative
    ]
