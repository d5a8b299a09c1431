"""The finite-map reference's offset population, from pair medians."""

from __future__ import annotations

import numpy as np

from app.domain.error_model.records import ErrorRecords
from app.evaluation.reference import MIN_PAIR_FIXES, pair_medians, traversal_offsets


def _records(pairs: dict[tuple[str, str], tuple[float, float]], n: int) -> ErrorRecords:
    rng = np.random.default_rng(0)
    rows = [(q, m, d) for (q, m), d in pairs.items() for _ in range(n)]
    return ErrorRecords(
        n_kpm=np.full(len(rows), 100),
        err_ego=np.array([d for _, _, d in rows]) + 0.01 * rng.normal(size=(len(rows), 2)),
        db_traversal=[m for _, m, _ in rows],
        query_traversal=[q for q, _, _ in rows],
        db_condition=["sunny"] * len(rows),
        query_condition=["sunny"] * len(rows),
        status=["ok"] * len(rows),
    )


def test_pair_medians_keys_every_pair_by_its_two_names() -> None:
    # the records' name columns are numpy strings, which drop a trailing "\x00": the
    # first version's separator, so every pair with enough fixes failed to split
    offsets = {"sunny_1": (0.5, -0.2), "sunny_2": (-0.3, 0.4), "fleet_sunny_01": (-0.2, -0.2)}
    pairs = {
        (q, m): (offsets[m][0] - offsets[q][0], offsets[m][1] - offsets[q][1])
        for q in offsets
        for m in offsets
        if q != m
    }
    medians = pair_medians(_records(pairs, MIN_PAIR_FIXES))
    assert set(medians) == set(pairs)
    for key, (median, fixes) in medians.items():
        assert fixes == MIN_PAIR_FIXES
        np.testing.assert_allclose(median, pairs[key], atol=0.02)
    b = traversal_offsets(medians)
    for t, want in offsets.items():  # sum(b) = 0, as the true offsets above
        np.testing.assert_allclose(b[t], want, atol=0.02)


def test_pairs_with_too_few_fixes_are_left_out() -> None:
    medians = pair_medians(_records({("a", "b"): (1.0, 0.0)}, MIN_PAIR_FIXES - 1))
    assert medians == {}
