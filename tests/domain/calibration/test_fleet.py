"""Calibration over many drives: pooled vs per-drive ECE, the drive bootstrap, the floor."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.calibration.fleet import (
    binomial_interval,
    drive_bootstrap,
    fleet_figures,
    pooled_scores,
    share_below,
)
from app.domain.calibration.floor import (
    DrivePopulation,
    floor_distribution,
    gaussian_population_ece,
)
from app.domain.calibration.metrics import (
    ECE_LEVELS,
    CoverageScores,
    bootstrap_mean_ci,
    expected_calibration_error,
    inclusion,
)
from app.domain.error_model.base import DEFAULT_LEVELS

LEVELS = np.asarray(DEFAULT_LEVELS)
# the Gaussian idealisation of the full loop: offsets S, per-fix scatter W (m^2)
S = np.array([[0.15, 0.17], [0.17, 0.43]])
W = np.array([[0.47, 0.03], [0.03, 0.24]])


def offset_drives(rng: np.random.Generator, n_drives: int, fixes: int) -> list[np.ndarray]:
    """Drives of one offset ~ N(0, S) each plus scatter ~ N(0, W) per fix."""
    Ls, Lw = np.linalg.cholesky(S), np.linalg.cholesky(W)
    return [rng.normal(size=2) @ Ls.T + rng.normal(size=(fixes, 2)) @ Lw.T for _ in range(n_drives)]


def _exact_sample() -> np.ndarray:
    rng = np.random.default_rng(99)
    Ls, Lw = np.linalg.cholesky(S), np.linalg.cholesky(W)
    return rng.normal(size=(200_000, 2)) @ Ls.T + rng.normal(size=(200_000, 2)) @ Lw.T


EXACT = _exact_sample()  # the exact predictive N(0, S + W), sampled once
BOUNDS = np.quantile(np.hypot(EXACT[:, 0], EXACT[:, 1]), LEVELS)


def exact_scores(drives: list[np.ndarray]) -> list[CoverageScores]:
    """Each drive scored by the exact predictive (radial regions)."""
    return [
        CoverageScores.from_inside(LEVELS, np.hypot(e[:, 0], e[:, 1])[:, None] <= BOUNDS)
        for e in drives
    ]


def test_pooled_ece_is_the_ece_of_all_fixes_and_differs_from_the_per_drive_one() -> None:
    rng = np.random.default_rng(0)
    drives = exact_scores(offset_drives(rng, 12, 500))
    pooled = pooled_scores(drives)
    assert pooled.n == 6000
    inc = np.concatenate([inclusion(d) for d in drives])
    mask = np.isin(np.round(LEVELS, 10), np.round(ECE_LEVELS, 10))
    by_hand = np.mean(np.abs(inc.mean(axis=0)[mask] - LEVELS[mask]))
    assert expected_calibration_error(pooled) == pytest.approx(by_hand)
    figs = fleet_figures({f"d{k}": d for k, d in enumerate(drives)}, n_boot=200)
    # one offset per drive: each drive's ECE is several points, the pooled one is small
    assert figs["per_drive"]["ece"]["median"] > 2 * figs["ece"]
    assert figs["drives"] == 12 and figs["fixes"] == 6000


def test_drive_bootstrap_covers_the_population_where_a_fix_bootstrap_does_not() -> None:
    """Fleets of 12 drives scored by the exact model: its coverage at 0.95 is 0.95 over
    the population, so a correct interval of the pooled coverage holds 0.95 about 95 %
    of the time; resampling fixes treats 6,000 fixes as independent and rarely does."""
    rng = np.random.default_rng(1)
    i95 = int(np.flatnonzero(np.isclose(LEVELS, 0.95))[0])
    hits_drive, hits_fix, trials = 0, 0, 100
    for t in range(trials):
        drives = exact_scores(offset_drives(rng, 12, 500))
        lo, hi = drive_bootstrap(drives, n_boot=400, seed=t)["coverage"]["0.95"]
        hits_drive += lo <= 0.95 <= hi
        flo, fhi = bootstrap_mean_ci(inclusion(pooled_scores(drives))[:, i95], n_boot=400)
        hits_fix += flo <= 0.95 <= fhi
    # bootstrap-t over 12 skewed drive values: ~0.9 here; 0.78 sits > 3 standard errors
    # (0.03) below. Resampling fixes: ~0.3
    assert hits_drive / trials > 0.78
    assert hits_fix / trials < 0.55


def test_binomial_interval_and_shares() -> None:
    lo, hi = binomial_interval(0, 20, ci=0.90)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.05 ** (1 / 20))  # exact at k = 0
    lo, hi = binomial_interval(10, 20)
    assert lo < 0.5 < hi and hi - lo < 0.45
    s = share_below([0.85, 0.93, 0.97, 0.79], 0.90)
    assert s["count"] == 2 and s["share"] == 0.5 and s["n"] == 4


@pytest.mark.parametrize("region", ["radial", "hdr"])
def test_floor_matches_the_analytic_perfect_model(region: str) -> None:
    """Drives drawn from a known offset population: the evaluation's floor (population
    estimated from the drives, perfect model scored on simulated fleets) matches the
    exact model's ECE for fleets of that size, pooled and per drive (three seeds: on
    each, within ~3 standard errors of the gap's seed-to-seed spread)."""
    gaps_pooled, gaps_single = [], []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        drives = offset_drives(rng, 24, 300)
        names = np.repeat([f"d{k:02d}" for k in range(24)], 300)
        pop = DrivePopulation.from_errors(
            names, np.full(names.size, "m"), np.full(names.size, "same"), np.concatenate(drives)
        )
        fd = floor_distribution(pop, np.full(names.size, "m"), LEVELS, region, n_drives=4,
                                worlds=150, seed=seed)  # fmt: skip
        fleet = gaussian_population_ece(S, W, 4, 300, LEVELS, rng, worlds=150, region=region)
        one = gaussian_population_ece(S, W, 1, 300, LEVELS, rng, worlds=300, region=region)
        gaps_pooled.append(np.median(fd.pooled) - np.median(fleet))
        gaps_single.append(np.median(fd.per_drive) - np.median(one))
        assert 0.02 < np.median(fleet) < 0.08  # the scale the issue quotes (~4-5 % over 4)
    assert abs(np.mean(gaps_pooled)) < 0.012
    assert abs(np.mean(gaps_single)) < 0.02
    assert max(abs(g) for g in gaps_pooled) < 0.025
