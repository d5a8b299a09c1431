from __future__ import annotations

import numpy as np
import pytest

from app.domain.calibration.metrics import (
    ECE_LEVELS,
    CoverageScores,
    block_length,
    bootstrap_ece,
    bootstrap_indices,
    bootstrap_mean_ci,
    calibration_report,
    coverage_at,
    coverage_warnings,
    expected_calibration_error,
    inclusion,
    observed_confidence,
    sharpness,
)
from app.domain.error_model.base import DEFAULT_LEVELS
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.fit import fit_error_models
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.synthetic import step_errors

LEVELS = np.asarray(DEFAULT_LEVELS)


def perfect_continuous(rng: np.random.Generator, n: int) -> CoverageScores:
    """A calibrated model of a continuous score: error i is inside level c iff U_i <= c."""
    u = rng.uniform(size=(n, 1))
    inside = u <= LEVELS[None, :]
    return CoverageScores.from_inside(LEVELS, inside, radius=np.broadcast_to(LEVELS, inside.shape))


def step_records(rng: np.random.Generator, n: int) -> ErrorRecords:
    err = step_errors(rng, n, p_zero=0.4)
    text = lambda v: np.full(n, v)  # noqa: E731
    return ErrorRecords(
        rng.integers(0, 400, n), err, text("db"), text("q"), text("day"), text("day"), text("ok")
    )


@pytest.fixture(scope="module")
def step_model() -> dict:
    # the "perfect" model of step-valued errors: its ECDF is the truth up to 1/sqrt(20000)
    train = step_records(np.random.default_rng(0), 20_000)
    cfg = ErrorModelConfig(gmm=None, grouping=None)
    return fit_error_models(train, cfg)


def test_a_calibrated_continuous_model_has_small_ece(rng: np.random.Generator) -> None:
    # 20,000 draws: ECE 0.0022 +- 0.0008 over seeds, > 9 standard deviations under 0.01
    # (5,000 gave 0.0044 +- 0.0016, 3.5)
    scores = perfect_continuous(rng, 20_000)
    assert expected_calibration_error(scores) < 0.01
    # no ties: the tie-aware ECE is the plain one
    assert expected_calibration_error(scores, tie_aware=True) == expected_calibration_error(scores)


def test_a_miscalibrated_model_is_caught(rng: np.random.Generator) -> None:
    # 20,000 draws: the coverage at 0.95 has a binomial standard error of 0.0033 and the
    # ECE one of ~0.002, so the tolerances are >= 5 of them (4,000 draws put the 0.02 on
    # the coverage 2.7 of them away and 0.01 on the ECE 1.4: seeds failed)
    u = rng.uniform(size=(20_000, 1))
    overconfident = CoverageScores.from_inside(LEVELS, u <= 0.7 * LEVELS[None, :])
    assert expected_calibration_error(overconfident) == pytest.approx(
        0.3 * np.mean(ECE_LEVELS), abs=0.01
    )
    cov = coverage_at(overconfident)
    assert set(cov) == {0.68, 0.95, 0.997}
    assert cov[0.95] == pytest.approx(0.665, abs=0.02)


def test_tie_aware_ece_sees_through_step_valued_data(step_model: dict) -> None:
    plain, tie_aware = [], []
    for seed in range(20):
        test = step_records(np.random.default_rng(100 + seed), 120)
        scores = score_records(step_model, test)
        assert scores.tie.any(), "errors exactly at the bound"
        plain.append(expected_calibration_error(scores))
        tie_aware.append(expected_calibration_error(scores, tie_aware=True, seed=seed))
    # a perfect model: tie-aware ECE is sampling noise (~3 % at n = 120), plain ECE is not
    assert np.mean(tie_aware) < 0.045
    assert np.mean(plain) > 0.10
    assert np.mean(plain) > 2.5 * np.mean(tie_aware)


def test_tie_breaking_is_seeded_and_keeps_regions_nested(step_model: dict) -> None:
    scores = score_records(step_model, step_records(np.random.default_rng(7), 500))
    a = inclusion(scores, tie_aware=True, seed=3)
    np.testing.assert_array_equal(a, inclusion(scores, tie_aware=True, seed=3))
    assert np.all(np.diff(a.astype(int), axis=1) >= 0), "inside at c implies inside at c' > c"
    plain = inclusion(scores)
    assert np.all(a <= plain), "tie-breaking only moves ties outside"


def test_bootstrap_interval(rng: np.random.Generator) -> None:
    small, large = perfect_continuous(rng, 200), perfect_continuous(rng, 5000)
    lo, hi = bootstrap_ece(small, n_boot=400, seed=1)
    assert lo <= expected_calibration_error(small) <= hi
    assert (lo, hi) == bootstrap_ece(small, n_boot=400, seed=1)
    lo_l, hi_l = bootstrap_ece(large, n_boot=400, seed=1)
    assert hi_l - lo_l < hi - lo


def test_sharpness_is_the_median_radius() -> None:
    radius = np.tile(np.arange(1.0, 6.0)[:, None], (1, LEVELS.size))
    scores = CoverageScores.from_inside(LEVELS, np.ones_like(radius, dtype=bool), radius)
    assert sharpness(scores) == {0.68: 3.0, 0.95: 3.0}


def test_report_and_subsets(rng: np.random.Generator) -> None:
    scores = perfect_continuous(rng, 600)
    rep = calibration_report(scores, n_boot=200)
    assert rep.n == 600 and rep.ece_ci[0] <= rep.ece <= rep.ece_ci[1]
    assert len(rep.observed) == LEVELS.size and set(rep.to_dict()) >= {
        "ece",
        "coverage",
        "sharpness",
    }
    half = scores.subset(np.arange(600) < 300)
    assert half.n == 300
    both = CoverageScores.concat([half, scores.subset(np.arange(600) >= 300)])
    np.testing.assert_array_equal(observed_confidence(both), observed_confidence(scores))
    with pytest.raises(ValueError, match="must be"):
        CoverageScores(
            LEVELS,
            np.ones((3, 2), bool),
            np.ones((3, 2), bool),
            np.ones((3, 2)),
            np.ones((3, 2)),
            np.ones((3, 2)),
        )


def test_coverage_warnings_judge_each_banded_level() -> None:
    assert coverage_warnings({0.68: 0.70, 0.95: 0.95, 0.997: 0.5}) == []  # 0.997 has no band
    over, cons = coverage_warnings({"0.68": 0.05, "0.95": 1.0, "0.997": 1.0})
    assert (over.level, over.verdict, over.observed) == (0.68, "overconfident", 0.05)
    assert (cons.level, cons.verdict, cons.band) == (0.95, "conservative", (0.90, 0.99))
    assert coverage_warnings({0.95: 0.899})[0].verdict == "overconfident"
    assert coverage_warnings({0.95: 0.90}) == coverage_warnings({0.95: 0.99}) == []  # edges in
    assert coverage_warnings({}) == []  # nothing scored, nothing judged
    assert cons.to_dict() == {"level": 0.95, "observed": 1.0, "band": [0.90, 0.99],
                              "verdict": "conservative"}  # fmt: skip


def test_block_bootstrap_indices_are_wrapped_runs() -> None:
    rng = np.random.default_rng(0)
    iid = bootstrap_indices(50, 20, rng)
    assert iid.shape == (20, 50) and iid.min() >= 0 and iid.max() < 50
    runs = bootstrap_indices(50, 20, rng, block=8)
    assert runs.shape == (20, 50)
    steps = np.diff(runs, axis=1)[:, :7]  # inside the first run: consecutive, wrapping
    assert np.all((steps == 1) | (steps == -49))
    again = bootstrap_indices(50, 20, np.random.default_rng(3), block=8)
    np.testing.assert_array_equal(again, bootstrap_indices(50, 20, np.random.default_rng(3), 8))
    assert bootstrap_indices(5, 2, rng, block=100).shape == (2, 5)  # block capped at n
    assert bootstrap_indices(0, 2, rng, block=4).shape == (2, 0)


def test_block_length_from_timestamps() -> None:
    assert block_length(np.arange(0, 100, 0.11), 30.0) == 273
    assert block_length([0.0, 1.67, 3.34, np.nan, 6.68], 30.0) == 18
    assert block_length([0.0], 30.0) == block_length(np.arange(5.0), 0.0) == 1


def test_block_intervals_cover_a_persistent_mean_that_independent_ones_miss() -> None:
    """Rows of runs sharing an offset (a traversal's fixes): the truth is the population
    mean 0; an independent resample is ~sqrt(run length) too narrow and misses it."""
    rng = np.random.default_rng(1)
    hit = {1: 0, 100: 0}
    width = {1: [], 100: []}
    for _ in range(40):
        x = np.repeat(rng.normal(size=10), 100) + 0.1 * rng.normal(size=1000)
        for block in hit:
            lo, hi = bootstrap_mean_ci(x, block=block, n_boot=400)
            hit[block] += int(lo <= 0.0 <= hi)
            width[block].append(float(hi - lo))
    # block: ~83 % coverage (33.0 +- 2.2 of 40 over 30 seeds); independent: ~14 % (5.7 +-
    # 2.1): each bound > 3 standard deviations from its mean (28 was 2.3: seeds failed)
    assert hit[100] >= 26 and hit[1] <= 13
    assert np.median(width[100]) > 5 * np.median(width[1])
    lo, hi = bootstrap_mean_ci(np.column_stack([np.zeros(30), np.ones(30)]), block=5)
    np.testing.assert_array_equal(lo, [0.0, 1.0])  # columns kept apart
    assert np.all(np.isnan(bootstrap_mean_ci(np.zeros((0, 3)))[0]))


def test_block_bootstrap_ece_is_wider_on_persistent_errors(rng: np.random.Generator) -> None:
    n = 600  # a calibrated model on errors that come in runs of 60 fixes
    u = np.repeat(rng.uniform(size=(10, 1)), 60, axis=0)
    scores = CoverageScores.from_inside(
        np.asarray(ECE_LEVELS), u <= np.asarray(ECE_LEVELS)[None, :]
    )
    lo1, hi1 = bootstrap_ece(scores, n_boot=300)
    lo60, hi60 = bootstrap_ece(scores, n_boot=300, block=60)
    assert hi60 - lo60 > 2 * (hi1 - lo1)
    assert calibration_report(scores, n_boot=50, block=60).to_dict()["bootstrap_block"] == 60
    assert scores.n == n
