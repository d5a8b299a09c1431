from __future__ import annotations

import numpy as np
import pytest

from app.domain.filters.motion import state_mean, state_residual
from app.domain.filters.reduction import (
    merge_pair,
    moment_match,
    pairwise_runnalls_costs,
    prune,
    reduce_mixture,
    runnalls_cost,
)
from app.domain.types import GaussianMixture

from ._sim import random_spd


def random_mixture(rng: np.random.Generator, k: int, n: int):
    w = rng.dirichlet(np.ones(k))
    means = rng.normal(scale=3.0, size=(k, n))
    covs = np.stack([random_spd(rng, n) for _ in range(k)])
    return w, means, covs


@pytest.mark.parametrize("k,n", [(2, 2), (3, 3), (5, 5)], ids=["k2n2", "k3n3", "k5n5"])
def test_merge_preserves_total_mean_and_cov(rng: np.random.Generator, k: int, n: int) -> None:
    w, means, covs = random_mixture(rng, k, n)
    x0, P0 = moment_match(w, means, covs)
    w_ij, x_ij, P_ij = merge_pair(w[0], means[0], covs[0], w[1], means[1], covs[1])
    w2 = np.concatenate([[w_ij], w[2:]])
    m2 = np.concatenate([x_ij[None], means[2:]])
    c2 = np.concatenate([P_ij[None], covs[2:]])
    x1, P1 = moment_match(w2, m2, c2)
    assert w_ij == pytest.approx(w[0] + w[1])
    np.testing.assert_allclose(x1, x0, atol=1e-12)
    np.testing.assert_allclose(P1, P0, atol=1e-12)


def test_merge_pair_paper_formula(rng: np.random.Generator) -> None:
    w, means, covs = random_mixture(rng, 2, 3)
    w_ij, x_ij, P_ij = merge_pair(w[0], means[0], covs[0], w[1], means[1], covs[1])
    d = means[0] - means[1]
    expect = (w[0] * covs[0] + w[1] * covs[1]) / w_ij + w[0] * w[1] / w_ij**2 * np.outer(d, d)
    np.testing.assert_allclose(P_ij, expect, atol=1e-12)
    np.testing.assert_allclose(x_ij, (w[0] * means[0] + w[1] * means[1]) / w_ij, atol=1e-12)


@pytest.mark.parametrize("k", [2, 4, 6], ids=["k2", "k4", "k6"])
def test_reduce_to_one_equals_moment_matching(rng: np.random.Generator, k: int) -> None:
    w, means, covs = random_mixture(rng, k, 3)
    rw, rm, rc = reduce_mixture(w, means, covs, 1)
    mm = GaussianMixture(w, means, covs).moment_matched()
    assert rw.shape == (1,) and rw[0] == pytest.approx(1.0)
    np.testing.assert_allclose(rm[0], mm.mean, atol=1e-12)
    np.testing.assert_allclose(rc[0], mm.cov, atol=1e-12)


@pytest.mark.parametrize("seed", range(5), ids=lambda s: f"seed{s}")
def test_runnalls_cost_non_negative(seed: int) -> None:
    rng = np.random.default_rng(seed)
    w, means, covs = random_mixture(rng, 2, 5)
    assert runnalls_cost(w[0], means[0], covs[0], w[1], means[1], covs[1]) >= 0.0


def test_runnalls_cost_zero_for_identical(rng: np.random.Generator) -> None:
    P = random_spd(rng, 5)
    x = rng.normal(size=5)
    assert runnalls_cost(0.3, x, P, 0.2, x, P) == pytest.approx(0.0, abs=1e-12)


def test_pairwise_costs_match_scalar(rng: np.random.Generator) -> None:
    w, means, covs = random_mixture(rng, 5, 4)
    ii, jj, B = pairwise_runnalls_costs(w, means, covs)
    assert len(B) == 10
    for i, j, b in zip(ii, jj, B, strict=True):
        assert b == pytest.approx(runnalls_cost(w[i], means[i], covs[i], w[j], means[j], covs[j]))


def test_reduce_merges_the_close_pair(rng: np.random.Generator) -> None:
    covs = np.stack([np.eye(2)] * 3)
    means = np.array([[0.0, 0.0], [0.1, 0.0], [50.0, 0.0]])
    w, m, _ = reduce_mixture(np.array([0.3, 0.3, 0.4]), means, covs, 2)
    np.testing.assert_allclose(w, [0.6, 0.4])
    np.testing.assert_allclose(m, [[0.05, 0.0], [50.0, 0.0]])


def test_reduce_keeps_small_mixture_unchanged(rng: np.random.Generator) -> None:
    w, means, covs = random_mixture(rng, 2, 3)
    rw, rm, rc = reduce_mixture(w, means, covs, 2)
    np.testing.assert_array_equal(rw, w)
    np.testing.assert_array_equal(rm, means)
    with pytest.raises(ValueError):
        reduce_mixture(w, means, covs, 0)


def test_prune_drops_light_components_and_renormalises(rng: np.random.Generator) -> None:
    _, means, covs = random_mixture(rng, 4, 2)
    w = np.array([0.5, 1e-6, 0.4999, 1e-4])
    pw, pm, _ = prune(w, means, covs, 1e-3)
    assert pw.sum() == pytest.approx(1.0)
    np.testing.assert_array_equal(pm, means[[0, 2]])
    # never drops everything: the heaviest survives a threshold above all weights
    pw, _, _ = prune(w, means, covs, 0.9)
    np.testing.assert_array_equal(pw, [1.0])


def test_merge_with_heading_residual_wraps() -> None:
    x_i = np.array([0.0, 0.0, np.pi - 0.1, 10.0, 0.0])
    x_j = np.array([0.0, 0.0, -np.pi + 0.1, 10.0, 0.0])
    P = np.eye(5) * 0.01
    _, x, Pm = merge_pair(0.5, x_i, P, 0.5, x_j, P, residual=state_residual, mean=state_mean)
    assert abs(state_residual(x, np.array([0, 0, np.pi, 0, 0]))[2]) < 1e-12
    # the spread is (0.2 / 2)^2, not (2 pi - 0.2)^2 / 4
    assert Pm[2, 2] == pytest.approx(0.01 + 0.01, abs=1e-12)
