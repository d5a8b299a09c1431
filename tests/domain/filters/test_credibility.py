from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.contours import hdr_level_of
from app.domain.filters.credibility import (
    DEFAULT_LEVELS,
    belief_position,
    chi2_2_quantile,
    credible_area,
    credible_level,
    in_credible_region,
    observed_confidence,
    position_marginal,
    position_marginal_mixture,
)
from app.domain.filters.state import GsfBelief, SpfBelief
from app.domain.types import Gaussian, GaussianMixture

G2 = Gaussian(np.array([1.0, -2.0]), np.array([[4.0, 1.2], [1.2, 2.0]]))
MIX2 = GaussianMixture(
    np.array([0.7, 0.3]),
    np.array([[0.0, 0.0], [6.0, 1.0]]),
    np.stack([np.eye(2), np.array([[3.0, 0.5], [0.5, 1.0]])]),
)


@pytest.mark.parametrize(
    "k,expected", [(1, 0.3935), (2, 0.8647), (3, 0.9889)], ids=["1sigma", "2sigma", "3sigma"]
)
def test_n_sigma_ellipses_hold_chi2_mass(k: int, expected: float) -> None:
    g = Gaussian(np.zeros(2), np.diag([4.0, 1.0]))
    assert credible_level(g, [2.0 * k, 0.0])[0] == pytest.approx(expected, abs=1e-4)


def test_chi2_quantiles_of_the_reported_levels() -> None:
    np.testing.assert_allclose(
        chi2_2_quantile(DEFAULT_LEVELS), [2.2789, 5.9915, 11.6183], atol=1e-4
    )


def test_gaussian_level_matches_hdr_of_single_component(rng) -> None:
    pts = G2.mean + rng.normal(scale=2.0, size=(50, 2))
    exact = credible_level(G2, pts)
    mc = hdr_level_of(GaussianMixture.single(G2), pts)
    np.testing.assert_allclose(mc, exact, atol=0.01)


@pytest.mark.parametrize("position", [G2, MIX2], ids=["gaussian", "mixture"])
def test_coverage_of_samples_is_nominal(rng, position) -> None:
    if isinstance(position, Gaussian):
        truth = rng.multivariate_normal(position.mean, position.cov, size=4000)
    else:
        k = rng.choice(2, size=4000, p=position.weights)
        truth = np.stack([rng.multivariate_normal(position.means[i], position.covs[i]) for i in k])
    observed = observed_confidence(
        credible_level(position, truth, n_samples=20_000), DEFAULT_LEVELS
    )
    np.testing.assert_allclose(observed, DEFAULT_LEVELS, atol=0.02)


def test_in_credible_region_shapes() -> None:
    inside = in_credible_region(G2, G2.mean)
    assert inside.shape == (3,) and inside.all()
    far = in_credible_region(G2, [[100.0, 0.0], [1.0, -2.0]])
    assert far.shape == (2, 3)
    np.testing.assert_array_equal(far, [[False] * 3, [True] * 3])


def test_gaussian_area_is_the_ellipse() -> None:
    area = credible_area(G2, [0.95])
    assert area[0] == pytest.approx(np.pi * 5.991465 * np.sqrt(np.linalg.det(G2.cov)), rel=1e-6)


def test_mixture_area_matches_ellipse_for_one_component() -> None:
    exact = credible_area(G2)
    mc = credible_area(GaussianMixture.single(G2), n_samples=50_000)
    np.testing.assert_allclose(mc, exact, rtol=0.03)


def test_mixture_area_of_separated_modes_is_the_sum() -> None:
    far = GaussianMixture(
        np.array([0.5, 0.5]), np.array([[0.0, 0.0], [1000.0, 0.0]]), np.stack([np.eye(2)] * 2)
    )
    # each mode holds half the mass: its level-c region is the level-c ellipse
    area = credible_area(far, [0.68, 0.95], n_samples=50_000)
    np.testing.assert_allclose(area, 2 * np.pi * chi2_2_quantile([0.68, 0.95]), rtol=0.03)


def test_marginals_of_state_beliefs() -> None:
    cov = np.diag([1.0, 2.0, 0.1, 4.0, 0.01])
    cov[0, 1] = cov[1, 0] = 0.3
    mean = np.array([1.0, 2.0, 0.5, 10.0, 0.0])
    g = position_marginal(Gaussian(mean, cov))
    np.testing.assert_array_equal(g.mean, [1.0, 2.0])
    np.testing.assert_array_equal(g.cov, cov[:2, :2])
    mix = GaussianMixture(np.array([0.25, 0.75]), np.stack([mean, mean + 1]), np.stack([cov, cov]))
    m2 = position_marginal_mixture(mix)
    assert m2.dim == 2
    np.testing.assert_array_equal(m2.weights, mix.weights)
    assert belief_position(SpfBelief(Gaussian(mean, cov), 0.0)).dim == 2
    assert isinstance(belief_position(GsfBelief(mix, 0.0)), GaussianMixture)
    with pytest.raises(ValueError, match="2-D"):
        credible_level(Gaussian(mean, cov), mean)
