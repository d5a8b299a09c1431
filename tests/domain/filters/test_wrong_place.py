"""Fixes that may be at a wrong place: the sigma-point filter's two-component likelihood."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.filters.gsf import error_mixture_of
from app.domain.filters.spf import SigmaPointFilter
from app.domain.types import Gaussian, Measurement

R = np.array([[1.0, 0.2], [0.2, 0.5]])
R_WP = 100.0**2 * np.eye(2)


def fix(t: float, xy, eps: float = 0.05) -> Measurement:
    return Measurement(t, np.asarray(xy, float), Gaussian(np.zeros(2), R),
                       wrong_place_prob=eps, wrong_place_cov=R_WP if eps else None)  # fmt: skip


@pytest.fixture
def track():
    spf = SigmaPointFilter()
    b = spf.initialize(fix(0.0, [0.0, 0.0]), 0.0)
    for k in range(1, 6):
        b = spf.update(b, fix(0.5 * k, [5.0 * k, 0.0])).posterior
    return spf, b


def test_a_fix_the_noise_explains_is_fused_as_without_the_wrong_place_part(track) -> None:
    spf, b = track
    near = spf.update(b, fix(3.0, [30.3, 0.2]))
    plain = spf.update(b, fix(3.0, [30.3, 0.2], eps=0.0))
    assert near.wrong_place_prob < 1e-3
    np.testing.assert_allclose(near.posterior.state.mean, plain.posterior.state.mean, atol=1e-2)
    np.testing.assert_allclose(near.posterior.state.cov, plain.posterior.state.cov, atol=2e-2)
    assert near.nis == pytest.approx(plain.nis)  # the gate tests the right-place innovation


def test_a_fix_tens_of_metres_off_leaves_the_track_where_it_was(track) -> None:
    spf, b = track
    far = spf.update(b, fix(3.0, [30.0, 40.0]))
    prior = spf.predict(b, 3.0)
    assert far.wrong_place_prob > 0.999
    assert not far.passed and not far.rejected  # weighed away, not gated
    shift = np.linalg.norm(far.posterior.state.mean[:2] - prior.state.mean[:2])
    assert shift < 0.05  # the wrong-place pair's gain: R_wp is 100 m wide
    plain = spf.update(b, fix(3.0, [30.0, 40.0], eps=0.0))
    assert np.linalg.norm(plain.posterior.state.mean[:2] - prior.state.mean[:2]) > 10.0


def test_an_ambiguous_fix_is_hedged_and_the_covariance_says_so(track) -> None:
    spf, b = track
    # about where right- and wrong-place explanations are equally likely
    probs, spreads = [], []
    for dy in (2.0, 4.0, 6.0, 8.0):
        u = spf.update(b, fix(3.0, [30.0, dy]))
        probs.append(u.wrong_place_prob)
        spreads.append(np.trace(u.posterior.state.cov[:2, :2]))
        np.linalg.cholesky(u.posterior.state.cov)  # PSD
    assert probs == sorted(probs) and probs[0] < 0.5 < probs[-1]
    mid = int(np.argmin(np.abs(np.array(probs) - 0.5)))
    plain = spf.update(b, fix(3.0, [30.0, 2.0 * (mid + 1)], eps=0.0))
    # neither hypothesis is taken as certain: wider than either alone
    assert spreads[mid] > np.trace(plain.posterior.state.cov[:2, :2])


def test_the_gsf_reads_the_same_two_components_from_a_gaussian_fix() -> None:
    mix = error_mixture_of(fix(0.0, [1.0, 2.0], eps=0.1))
    np.testing.assert_allclose(mix.weights, [0.9, 0.1])
    np.testing.assert_allclose(mix.covs[0], R)
    np.testing.assert_allclose(mix.covs[1], R_WP)
    assert error_mixture_of(fix(0.0, [1.0, 2.0], eps=0.0)).n_components == 1


@pytest.mark.parametrize("eps", [-0.1, 1.0, float("nan")])
def test_a_wrong_place_probability_outside_0_1_is_refused(eps: float) -> None:
    with pytest.raises(ValueError, match="wrong_place_prob"):
        fix(0.0, [0.0, 0.0], eps=eps)


def test_a_wrong_place_probability_needs_its_spread() -> None:
    with pytest.raises(ValueError, match="wrong_place_cov"):
        Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), R), wrong_place_prob=0.1)


# ---------------------------------------------------------------- a stream with wrong places


def _truth(rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
    """A car at 5-15 m/s whose turn rate wanders within +-0.5 rad/s: (n, 5) states."""
    from app.domain.filters.motion import ctrv_transition

    x = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi), 10.0, 0.0])
    out = [x.copy()]
    for _ in range(n - 1):
        x = ctrv_transition(x, dt)
        x[4] = np.clip(0.8 * x[4] + rng.normal(0.0, 0.08), -0.5, 0.5)
        x[3] = np.clip(x[3] + rng.normal(0.0, 0.3), 5.0, 15.0)
        out.append(x.copy())
    return np.array(out)


def _mean_errors(rng: np.random.Generator, kind: str, n: int = 60, dt: float = 0.5):
    """Mean position error of the product filter fed every fix (10 % of them 20-60 m
    away, told eps = 0.1), and of the same filter fed only the right-place ones."""
    from app.domain.filters import GaussianSumFilter, GsfConfig, product_config
    from app.domain.types import GaussianMixture

    cfg = product_config("car")
    truth = _truth(rng, n, dt)
    wrong = rng.uniform(size=n) < 0.1
    wrong[0] = False
    xy = truth[:, :2] + rng.multivariate_normal([0.0, 0.0], R, n)
    ang, dist = rng.uniform(0, 2 * np.pi, n), rng.uniform(20.0, 60.0, n)
    off = dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    xy[wrong] = truth[wrong, :2] + off[wrong]
    mix = GaussianMixture(np.array([0.9, 0.1]), np.zeros((2, 2)), np.stack([R, R_WP]))

    def feed(everything: bool) -> float:
        flt = SigmaPointFilter(cfg) if kind == "spf" else GaussianSumFilter(GsfConfig(spf=cfg))
        belief, errors = None, []
        for k in range(n):
            if wrong[k] and not everything:
                belief = flt.predict(belief, k * dt)  # the right-place stream: no fix here
            else:
                m = fix(k * dt, xy[k], eps=0.1 if everything else 0.0)
                if everything and kind == "gsf":  # as the GMM with its wrong-place floor
                    m = Measurement(k * dt, xy[k], Gaussian(np.zeros(2), R), mix)
                belief = (flt.initialize(m, truth[0, 2]) if belief is None
                          else flt.update(belief, m).posterior)  # fmt: skip
            errors.append(np.linalg.norm(belief.summary().mean[:2] - truth[k, :2]))
        return float(np.mean(errors[1:]))

    return feed(True), feed(False)


@pytest.mark.parametrize("kind", ["spf", "gsf"])
@pytest.mark.parametrize("seed", [0, 1])
def test_ten_percent_wrong_places_cost_the_product_filter_under_a_fifth(
    kind: str, seed: int
) -> None:
    """Over 8 drives of 30 s (2 Hz fixes), the product filter fed every fix stays within
    1.2x of the same filter fed only the right-place fixes. Over 100 drives the ratio
    is 1.00 (SPF: every wrong place weighed away) and 1.05 (GSF); 8-drive batches give
    1.049 +- 0.044 for the GSF, 3.4 standard deviations under 1.2."""
    rng = np.random.default_rng(seed)
    pairs = np.array([_mean_errors(rng, kind) for _ in range(8)])
    assert pairs[:, 0].sum() <= 1.2 * pairs[:, 1].sum()
