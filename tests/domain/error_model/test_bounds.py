from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.bounds import (
    BORROWED,
    INSUFFICIENT,
    OK,
    compress_ecdf,
    conformal_rank,
    ecdf_at,
    ecdf_masses,
    enforce_monotone_bounds,
    kish_effective_size,
    weighted_conformal_quantiles,
)


@pytest.mark.parametrize(
    ("n", "level", "rank"),
    [
        (19, 0.95, 19),
        (18, 0.95, 19),
        (99, 0.5, 50),
        (100, 0.05, 6),
        (332, 0.997, 333),
        (333, 0.997, 333),
    ],
    ids=["n19-95", "n18-95", "n99-50", "n100-05", "n332-997", "n333-997"],
)
def test_conformal_rank(n: int, level: float, rank: int) -> None:
    assert conformal_rank(n, level) == rank


@pytest.mark.parametrize("n", [5, 37, 400], ids=["n5", "n37", "n400"])
def test_equal_weights_give_the_rank_rule(rng: np.random.Generator, n: int) -> None:
    v = rng.exponential(size=n)
    levels = np.array([0.05, 0.5, 0.68, 0.9, 0.95, 0.997])
    bounds, ok = weighted_conformal_quantiles(v, None, levels)
    s = np.sort(v)
    for c, b, good in zip(levels, bounds, ok, strict=True):
        r = conformal_rank(n, c)
        assert good == (r <= n)
        assert b == (s[r - 1] if r <= n else np.inf)


@pytest.mark.parametrize("n", [9, 20, 60], ids=["n9", "n20", "n60"])
@pytest.mark.parametrize("level", [0.5, 0.8, 0.9], ids=["c50", "c80", "c90"])
def test_conformal_bound_covers_on_exchangeable_data(n: int, level: float) -> None:
    # 4000 independent seeds: n calibration draws and one fresh draw each
    hits = []
    for seed in range(4000):
        x = np.random.default_rng(seed).standard_cauchy(n + 1) ** 2  # heavy-tailed scores
        bound, ok = weighted_conformal_quantiles(x[:n], None, [level])
        assert ok[0]
        hits.append(x[n] <= bound[0])
    exact = conformal_rank(n, level) / (n + 1)  # the coverage theory gives, >= c
    se = np.sqrt(exact * (1 - exact) / 4000)
    assert exact >= level
    assert np.mean(hits) >= level - 3 * se
    assert abs(np.mean(hits) - exact) < 4 * se


def test_the_plain_empirical_quantile_would_under_cover() -> None:
    # n = 20, c = 0.9: rank ceil(n c) = 18 covers 18/21 < 0.9; ceil((n+1) c) = 19 covers 19/21
    assert conformal_rank(20, 0.9) == 19 and 19 / 21 >= 0.9 > 18 / 21


def test_too_few_samples_are_flagged_not_extrapolated() -> None:
    bounds, ok = weighted_conformal_quantiles(np.arange(1.0, 11.0), None, [0.5, 0.9, 0.95, 0.997])
    assert ok.tolist() == [True, True, False, False]
    assert bounds[1] == 10.0  # rank 10 of 10: the largest error
    assert np.isinf(bounds[2:]).all()


def test_weighted_quantile_uses_the_effective_size() -> None:
    v = np.arange(1.0, 101.0)
    w = np.where(v <= 50, 3.0, 1.0)  # uneven weights: n_eff < 100
    n_eff = kish_effective_size(w)
    assert 50 < n_eff < 100
    bounds, ok = weighted_conformal_quantiles(v, w, [0.5, 0.99])
    cum = np.cumsum(w) / w.sum()
    assert cum[int(bounds[0]) - 1] >= 0.5 * (n_eff + 1) / n_eff
    assert not ok[1]  # 0.99 (n_eff + 1) / n_eff > 1


def test_monotone_enforcement_raises_bounds_and_borrows() -> None:
    # rows: bins by increasing n_kpm; cols: levels. Raw data violates monotonicity
    # (bin 1 wider than bin 0 at the first level) and bins 1, 2 lack samples at level 2.
    raw = np.array(
        [
            [1.0, 2.0, 5.0],
            [1.5, 1.8, np.inf],
            [0.5, 1.0, np.inf],
        ]
    )
    out, status = enforce_monotone_bounds(raw)
    assert np.all(np.diff(out, axis=0) <= 0), "bounds must not grow with n_kpm"
    assert np.all(out[np.isfinite(raw)] >= raw[np.isfinite(raw)]), "never lowered"
    np.testing.assert_array_equal(out[:, 0], [1.5, 1.5, 0.5])
    np.testing.assert_array_equal(out[:, 2], [5.0, 5.0, 5.0])
    assert status[:, 2].tolist() == [OK, BORROWED, BORROWED]


def test_nothing_to_borrow_stays_insufficient() -> None:
    raw = np.array([[np.inf], [np.inf], [3.0]])
    out, status = enforce_monotone_bounds(raw)
    assert np.isinf(out[:2, 0]).all()
    assert status[:, 0].tolist() == [INSUFFICIENT, INSUFFICIENT, OK]


def test_ecdf_compression(rng: np.random.Generator) -> None:
    steps = rng.integers(0, 5, 500) * 2.5
    radii, probs = compress_ecdf(steps, None, max_knots=64)
    np.testing.assert_array_equal(radii, np.unique(steps))  # exact for step data
    assert ecdf_at(radii, probs, 5.0) == np.mean(steps <= 5.0)
    assert ecdf_at(radii, probs, -1.0) == 0.0

    v = rng.exponential(size=5000)
    radii, probs = compress_ecdf(v, None, max_knots=100)
    assert radii.size <= 100
    for x in (0.1, 0.7, 2.0):
        true = np.mean(v <= x)
        assert true - 0.0101 <= ecdf_at(radii, probs, x) <= true  # a lower bound within 1/K


def test_ecdf_masses_find_the_atom() -> None:
    v = np.array([0.0, 0.0, 2.5, 2.5, 2.5, 5.0])
    below, at = ecdf_masses(v, None, np.array([2.5, 3.0, np.inf]))
    np.testing.assert_allclose(below, [2 / 6, 5 / 6, 1.0])
    np.testing.assert_allclose(at, [3 / 6, 0.0, 0.0])
