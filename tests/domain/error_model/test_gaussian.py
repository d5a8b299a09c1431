from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.error_model.base import DEFAULT_LEVELS, POOLED, CellSample
from app.domain.error_model.binning import NkpmBinning
from app.domain.error_model.frames import ego_to_map, map_to_ego
from app.domain.error_model.gaussian import (
    GaussianConfig,
    GaussianErrorModel,
    calibrated_covariance,
    fit_gaussian_cells,
    mahalanobis_sq,
)
from app.domain.error_model.synthetic import step_errors
from app.domain.types import FloatArray

SIGMA = np.array([[4.0, 0.6], [0.6, 0.5]])  # along-track wider than cross-track
LEVELS = np.asarray(DEFAULT_LEVELS)


def model_of(*bins: FloatArray, config: GaussianConfig | None = None) -> GaussianErrorModel:
    """A Gaussian model with one bin per error array (bins 0, 100, 200, ... in n_kpm)."""
    cells = fit_gaussian_cells(
        [CellSample.unweighted(d) for d in bins], LEVELS, config or GaussianConfig()
    )
    binning = NkpmBinning(tuple(100.0 * i for i in range(len(bins))))
    return GaussianErrorModel("t", binning, LEVELS, {POOLED: cells})


def test_coverage_on_fresh_gaussian_samples_matches_every_level(rng: np.random.Generator) -> None:
    n_fit, n_test = 3000, 6000
    model = model_of(rng.multivariate_normal([0, 0], SIGMA, n_fit))
    fresh = rng.multivariate_normal([0, 0], SIGMA, n_test)
    u = model.predict(50, 0.0)
    observed = np.array([np.mean(u.contains(fresh, c)) for c in LEVELS])
    # sampling error of the fitted quantile and of the fresh sample
    tol = 4 * np.sqrt(LEVELS * (1 - LEVELS) * (1 / n_fit + 1 / n_test)) + 1 / n_fit
    assert np.all(np.abs(observed - LEVELS) <= tol), np.round(observed - LEVELS, 4)
    assert u.status == ("ok",) * LEVELS.size


def test_covariance_recovers_a_gaussian_and_calibrates_its_ellipse(
    rng: np.random.Generator,
) -> None:
    delta = rng.multivariate_normal([0, 0], SIGMA, 4000)
    cov, ok = calibrated_covariance(delta, np.full(4000, 1 / 4000), level=0.95, floor=0.01)
    assert ok
    np.testing.assert_allclose(cov, SIGMA, rtol=0.12, atol=0.05)
    fresh = rng.multivariate_normal([0, 0], SIGMA, 4000)
    # 0.949 +- 0.0047 over 30 seeds (the fitted R's and the fresh sample's noise): the
    # tolerance is 4 standard deviations (0.015 was 3.0)
    assert np.mean(mahalanobis_sq(fresh, cov) <= -2 * np.log(0.05)) == pytest.approx(0.95, abs=0.02)


def test_covariance_with_outliers_still_covers_its_level(rng: np.random.Generator) -> None:
    inliers = rng.multivariate_normal([0, 0], SIGMA, 900)
    angles = rng.uniform(0, 2 * np.pi, 100)
    far = rng.uniform(20, 300, 100)[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    delta = np.concatenate([inliers, far])  # 10 % wrong-place errors
    model = model_of(delta)
    cell = model.cells[POOLED][0]
    # R is calibrated at 0.95: its ellipse holds >= 95 % of the errors, outliers included
    assert np.mean(mahalanobis_sq(delta, cell.cov) <= -2 * np.log(0.05)) >= 0.95
    # ... while the plain second moment is dominated by the outliers
    assert np.trace(cell.cov_second_moment) > 50 * np.trace(SIGMA)


@pytest.mark.parametrize(
    ("heading", "expected_cov", "expected_point"),
    [
        (0.0, [[9.0, 2.0], [2.0, 1.0]], [3.0, 1.0]),
        (np.pi / 2, [[1.0, -2.0], [-2.0, 9.0]], [-1.0, 3.0]),
        (np.pi, [[9.0, 2.0], [2.0, 1.0]], [-3.0, -1.0]),
        (-np.pi / 2, [[1.0, -2.0], [-2.0, 9.0]], [1.0, -3.0]),
    ],
    ids=["east", "north", "west", "south"],
)
def test_rotation_ego_to_map(heading: float, expected_cov: list, expected_point: list) -> None:
    # a vehicle heading north (pi/2) has its along-track (ego x) axis on map y
    cov_ego = np.array([[9.0, 2.0], [2.0, 1.0]])
    fitted = model_of(np.zeros((50, 2)))
    cell = replace(fitted.cells[POOLED][0], cov=cov_ego)  # pin R to a known ego-frame matrix
    model = replace(fitted, cells={POOLED: (cell,)})
    u = model.predict(10, heading)
    np.testing.assert_allclose(u.covariance, expected_cov, atol=1e-12)
    np.testing.assert_allclose(u.mixture.covs[0], expected_cov, atol=1e-12)
    np.testing.assert_allclose(u.as_gaussian().mean, [0.0, 0.0])
    point = ego_to_map(np.array([[3.0, 1.0]]), heading)[0]
    np.testing.assert_allclose(point, expected_point, atol=1e-12)
    np.testing.assert_allclose(map_to_ego(point[None], heading)[0], [3.0, 1.0], atol=1e-12)


def test_bounds_are_monotone_even_when_the_raw_data_is_not(rng: np.random.Generator) -> None:
    # the middle bin is noisier than the low bin, the top bin is tiny
    low = rng.normal(0, 1.0, (400, 2))
    mid = rng.normal(0, 3.0, (400, 2))
    high = rng.normal(0, 0.5, (30, 2))
    model = model_of(low, mid, high)
    raw = np.stack([c.raw_bounds for c in model.cells[POOLED]])
    bounds = np.stack([c.bounds for c in model.cells[POOLED]])
    assert np.any(np.diff(raw, axis=0)[np.isfinite(np.diff(raw, axis=0))] > 0), (
        "the raw data violates it"
    )
    assert np.all(np.diff(bounds, axis=0) <= 0)
    assert np.all(bounds[np.isfinite(raw)] >= raw[np.isfinite(raw)])
    top = model.predict(5000, 0.0, levels=[0.68, 0.997])
    assert top.status == ("ok", "borrowed")  # 30 samples cannot bound 0.997 on their own
    assert np.isfinite(top.bounds).all()


def test_insufficient_samples_are_reported_at_query_time(rng: np.random.Generator) -> None:
    model = model_of(rng.normal(0, 1.0, (10, 2)))
    u = model.predict(10, 0.3, levels=[0.5, 0.9, 0.95, 0.997])
    assert u.status == ("ok", "ok", "insufficient", "insufficient")
    assert u.insufficient
    assert np.isinf(u.bounds[2:]).all() and np.isfinite(u.bounds[:2]).all()
    assert u.provenance.n_samples == 10 and u.provenance.group_used == POOLED


def test_probability_within_a_radius_is_the_bin_ecdf(rng: np.random.Generator) -> None:
    delta = step_errors(rng, 400)
    model = model_of(delta)
    norms = np.hypot(delta[:, 0], delta[:, 1])
    for r in (0.0, 2.5, 4.0, 100.0):
        u = model.predict(10, 1.0, radius=r)
        assert u.prob_within == pytest.approx(np.mean(norms <= r))
        assert u.radius == r


def test_uncertainty_becomes_a_filter_measurement(rng: np.random.Generator) -> None:
    model = model_of(rng.multivariate_normal([0, 0], SIGMA, 200))
    u = model.predict(10, np.pi / 2)
    z = u.to_measurement(12.5, np.array([3.0, 4.0]), n_kpm=10)
    np.testing.assert_array_equal(z.error.cov, u.covariance)
    assert z.error_mixture is not None and z.error_mixture.n_components == 1
    assert z.source["traversal"] == "t" and z.source["n_kpm"] == 10 and z.source["bin"] == 0


def test_unknown_levels_are_refused(rng: np.random.Generator) -> None:
    model = model_of(rng.normal(size=(100, 2)))
    with pytest.raises(ValueError, match="not in the fitted grid"):
        model.predict(10, 0.0, levels=[0.42])
