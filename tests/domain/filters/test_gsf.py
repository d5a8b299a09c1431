from __future__ import annotations

import numpy as np
import pytest

from app.domain.filters.config import GsfConfig, InitialPrior, SpfConfig
from app.domain.filters.credibility import (
    DEFAULT_LEVELS,
    credible_level,
    position_marginal_mixture,
)
from app.domain.filters.gsf import GaussianSumFilter
from app.domain.filters.motion import Odometry, state_residual
from app.domain.filters.spf import SigmaPointFilter
from app.domain.filters.state import GsfBelief, OutOfOrderMeasurement
from app.domain.types import Gaussian, GaussianMixture, Measurement

from ._sim import gaussian_fix, initial_truth, mixture_fix, random_spd, step_truth

ERROR_MIXTURE = GaussianMixture(
    np.array([0.6, 0.3, 0.1]),
    np.array([[0.0, 0.0], [4.0, 2.0], [-6.0, 3.0]]),
    np.stack([np.diag([1.0, 2.0]), np.array([[6.0, 1.5], [1.5, 3.0]]), np.eye(2) * 12.0]),
)
CONSISTENT = SpfConfig(
    prior=InitialPrior(heading_std=0.1, speed_mean=10.0, speed_std=2.0, yaw_rate_std=0.05)
)


def test_one_component_gsf_equals_spf(rng) -> None:
    spf = SigmaPointFilter(CONSISTENT)
    gsf = GaussianSumFilter(GsfConfig(spf=CONSISTENT))
    truth, heading = initial_truth(rng, CONSISTENT)
    first = gaussian_fix(rng, 0.0, truth[:2], np.eye(2) * 4)
    b_spf, b_gsf = spf.initialize(first, heading), gsf.initialize(first, heading)
    for k in range(1, 12):
        truth = step_truth(rng, truth, 0.5, CONSISTENT)
        R = random_spd(rng, 2, scale=3.0)
        m = Measurement(0.5 * k, truth[:2] + rng.normal(size=2), Gaussian(np.array([0.3, -0.2]), R))
        if k % 4 == 0:
            u_spf = spf.update_odometry(b_spf, Odometry(0.5 * k, speed=truth[3], yaw_rate=truth[4]))
            u_gsf = gsf.update_odometry(b_gsf, Odometry(0.5 * k, speed=truth[3], yaw_rate=truth[4]))
        else:
            u_spf, u_gsf = spf.update(b_spf, m), gsf.update(b_gsf, m)
        assert u_gsf.posterior.mixture.n_components == 1
        summary = u_gsf.posterior.summary()
        np.testing.assert_allclose(summary.mean, u_spf.posterior.state.mean, atol=1e-10, rtol=0)
        np.testing.assert_allclose(summary.cov, u_spf.posterior.state.cov, atol=1e-10, rtol=0)
        np.testing.assert_allclose(
            u_gsf.prior.summary().cov, u_spf.prior.state.cov, atol=1e-10, rtol=0
        )
        np.testing.assert_allclose(u_gsf.innovation, u_spf.innovation, atol=1e-10, rtol=0)
        np.testing.assert_allclose(u_gsf.S, u_spf.S, atol=1e-10, rtol=0)
        assert u_gsf.nis == pytest.approx(u_spf.nis, abs=1e-10)
        assert u_gsf.log_likelihood == pytest.approx(u_spf.log_likelihood, abs=1e-10)
        assert u_gsf.passed == u_spf.passed
        b_spf, b_gsf = u_spf.posterior, u_gsf.posterior


def two_mixand_prior() -> GsfBelief:
    """A 0.7 / 0.3 state mixture at t = 1 s, the mixands 3 m apart."""
    return GsfBelief(
        GaussianMixture(
            np.array([0.7, 0.3]),
            np.array([[0.0, 0.0, 0.1, 10.0, 0.0], [3.0, -1.0, 0.2, 9.0, 0.01]]),
            np.stack(
                [np.diag([4.0, 4.0, 0.01, 1.0, 0.001]), np.diag([2.0, 5.0, 0.02, 2.0, 0.002])]
            ),
        ),
        1.0,
    )


def test_pair_weights_follow_the_paper(rng) -> None:
    cfg = GsfConfig(spf=CONSISTENT, max_components=6, prune_threshold=0.0)
    gsf = GaussianSumFilter(cfg)
    prior = two_mixand_prior()
    z = np.array([2.0, 1.0])
    upd = gsf.update(prior, Measurement(1.0, z, ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE))
    expected = []
    for j in range(2):
        c = gsf.spf.correct(
            prior.mixture.means[j],
            prior.mixture.covs[j],
            z - ERROR_MIXTURE.means,
            ERROR_MIXTURE.covs,
        )
        for comp in range(3):
            y, S = c.innovations[comp], c.S[comp]
            lik = np.exp(-0.5 * y @ np.linalg.solve(S, y)) / (2 * np.pi * np.sqrt(np.linalg.det(S)))
            expected.append(prior.mixture.weights[j] * ERROR_MIXTURE.weights[comp] * lik)
    expected = np.array(expected)
    np.testing.assert_allclose(upd.posterior.mixture.weights, expected / expected.sum(), rtol=1e-10)
    assert upd.log_likelihood == pytest.approx(np.log(expected.sum()), abs=1e-10)
    assert upd.pair_nis.shape == (6,)


@pytest.mark.parametrize("temper", [True, False], ids=["tempered", "untempered"])
def test_persistent_fixes_temper_the_weight_evidence(temper: bool) -> None:
    # rho = 0.5: consecutive fixes carry (1 - rho) / (1 + rho) = 1/3 of independent
    # evidence about which mixand is right; the Kalman updates use the white part
    cfg = GsfConfig(spf=CONSISTENT, max_components=6, prune_threshold=0.0, temper_weights=temper)
    gsf = GaussianSumFilter(cfg)
    prior = two_mixand_prior()
    z = np.array([2.0, 1.0])
    fix = Measurement(1.0, z, ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE,
                      persistent_fraction=0.5)  # fmt: skip
    upd = gsf.update(prior, fix)
    share = 1.0 / 3.0 if temper else 1.0
    log_w, log_ev = [], []
    for j in range(2):
        c = gsf.spf.correct(prior.mixture.means[j], prior.mixture.covs[j],
                            z - ERROR_MIXTURE.means, 0.5 * ERROR_MIXTURE.covs)  # fmt: skip
        for comp in range(3):
            base = np.log(prior.mixture.weights[j] * ERROR_MIXTURE.weights[comp])
            log_w.append(base + share * c.log_likelihood[comp])
            log_ev.append(base + c.log_likelihood[comp])
    w = np.exp(np.array(log_w) - np.max(log_w))
    np.testing.assert_allclose(upd.posterior.mixture.weights, w / w.sum(), rtol=1e-10)
    # the reported predictive likelihood is never tempered
    assert upd.log_likelihood == pytest.approx(np.log(np.sum(np.exp(log_ev))), abs=1e-10)


def test_tempering_leaves_independent_fixes_exact(rng) -> None:
    on, off = (
        GaussianSumFilter(GsfConfig(spf=CONSISTENT)),
        GaussianSumFilter(GsfConfig(spf=CONSISTENT, temper_weights=False)),
    )
    truth, heading = initial_truth(rng, CONSISTENT)
    b_on = b_off = on.initialize(mixture_fix(rng, 0.0, truth[:2], ERROR_MIXTURE), heading)
    for k in range(1, 20):
        truth = step_truth(rng, truth, 0.5, CONSISTENT)
        m = mixture_fix(rng, 0.5 * k, truth[:2], ERROR_MIXTURE)
        b_on, b_off = on.update(b_on, m).posterior, off.update(b_off, m).posterior
        assert b_on.to_dict() == b_off.to_dict()


@pytest.mark.parametrize("max_components", [1, 2, 4], ids=lambda n: f"N={n}")
def test_weights_normalised_and_covariances_psd_over_many_updates(rng, max_components: int) -> None:
    gsf = GaussianSumFilter(GsfConfig(spf=CONSISTENT, max_components=max_components))
    truth, heading = initial_truth(rng, CONSISTENT)
    b = gsf.initialize(mixture_fix(rng, 0.0, truth[:2], ERROR_MIXTURE), heading)
    for k in range(1, 101):
        truth = step_truth(rng, truth, 0.5, CONSISTENT)
        mix = GaussianMixture(rng.dirichlet(np.ones(3)), ERROR_MIXTURE.means, ERROR_MIXTURE.covs)
        b = gsf.update(b, mixture_fix(rng, 0.5 * k, truth[:2], mix)).posterior
        w = b.mixture.weights
        assert b.mixture.n_components <= max_components
        assert np.all(w >= 0.0) and w.sum() == pytest.approx(1.0, abs=1e-12)
        for P in b.mixture.covs:
            np.testing.assert_array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0.0


def test_initialize_from_error_mixture() -> None:
    gsf = GaussianSumFilter()
    m = Measurement(3.0, np.array([100.0, 50.0]), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE)
    b = gsf.initialize(m, heading=0.5)
    assert b.mixture.n_components == 2 and b.timestamp == 3.0
    expect_xy = m.position - ERROR_MIXTURE.weights @ ERROR_MIXTURE.means
    np.testing.assert_allclose(b.summary().mean[:2], expect_xy, atol=1e-9)
    np.testing.assert_allclose(
        b.summary().cov[:2, :2], ERROR_MIXTURE.moment_matched().cov, atol=1e-9
    )
    np.testing.assert_allclose(b.mixture.means[:, 2], 0.5)


def test_gsf_without_error_mixture_uses_the_gaussian() -> None:
    gsf = GaussianSumFilter()
    m = Measurement(0.0, np.array([1.0, 2.0]), Gaussian(np.zeros(2), np.eye(2)))
    b = gsf.initialize(m, 0.0)
    assert b.mixture.n_components == 1


@pytest.mark.parametrize("reject", [False, True], ids=["reject-off", "reject-on"])
def test_gsf_outlier_rejection(rng, reject: bool) -> None:
    cfg = GsfConfig(spf=SpfConfig(reject_outliers=reject))
    gsf = GaussianSumFilter(cfg)
    b = gsf.initialize(
        Measurement(0.0, np.zeros(2), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE), 0.0
    )
    for k in range(1, 6):
        b = gsf.update(
            b,
            Measurement(
                float(k), np.array([10.0 * k, 0.0]), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE
            ),
        ).posterior
    upd = gsf.update(
        b, Measurement(6.0, np.array([60.0, 100.0]), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE)
    )
    assert not upd.passed and upd.rejected is reject
    assert (upd.posterior.mixture is upd.prior.mixture) is reject
    assert upd.posterior.failed_run == 1


def test_gsf_out_of_order() -> None:
    gsf = GaussianSumFilter()
    b = gsf.initialize(
        Measurement(2.0, np.zeros(2), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE), 0.0
    )
    with pytest.raises(OutOfOrderMeasurement):
        gsf.predict(b, 1.0)
    assert gsf.predict(b, 2.0) is b


def test_summary_heading_is_circular() -> None:
    means = np.array([[0.0, 0.0, np.pi - 0.1, 5.0, 0.0], [0.0, 0.0, -np.pi + 0.1, 5.0, 0.0]])
    covs = np.stack([np.eye(5) * 0.01] * 2)
    s = GsfBelief(GaussianMixture(np.array([0.5, 0.5]), means, covs), 0.0).summary()
    assert abs(state_residual(s.mean, np.array([0, 0, np.pi, 0, 0]))[2]) < 1e-12
    assert s.cov[2, 2] == pytest.approx(0.01 + 0.01)


def test_gsf_consistent_with_mixture_noise(rng) -> None:
    gsf = GaussianSumFilter(GsfConfig(spf=CONSISTENT))
    nis, levels = [], []
    for _ in range(25):
        truth, heading = initial_truth(rng, CONSISTENT)
        b = gsf.initialize(mixture_fix(rng, 0.0, truth[:2], ERROR_MIXTURE), heading)
        for k in range(1, 31):
            truth = step_truth(rng, truth, 0.5, CONSISTENT)
            upd = gsf.update(b, mixture_fix(rng, 0.5 * k, truth[:2], ERROR_MIXTURE))
            b = upd.posterior
            nis.append(upd.nis)
            pos = position_marginal_mixture(b.mixture)
            levels.append(credible_level(pos, truth[:2], n_samples=4000)[0])
    lv = np.array(levels)
    observed = np.array([np.mean(lv <= c) for c in DEFAULT_LEVELS])
    # the moment-matched innovation has the predictive covariance, so E[NIS] = 2.
    # Over seeds 1-3 mean NIS 2.21 / 2.21 / 2.12 and credibility 0.663-0.713 /
    # 0.927-0.948 / 0.992 (sd: NIS ~0.05, credibility ~0.028 / ~0.011): the tolerances were 0.3 and
    # 0.05 / 0.03, 1.8-2.4 sd from those; now >= 3 sd (0.99 at 99.7 % never moved).
    assert np.mean(nis) == pytest.approx(2.0, abs=0.4)
    assert np.all(np.abs(observed - DEFAULT_LEVELS) <= [0.09, 0.045, 0.015])


def test_a_wrong_place_floor_keeps_the_gsf_from_following_a_far_fix() -> None:
    """The error model's mixture without a broad component says +-2 m; a fix 370 m away
    then drags the track hundreds of metres. With the map's wrong-place floor (weight
    1e-5, 200 m) the pair with the floor explains it and the track stays."""
    core = GaussianMixture(np.array([0.7, 0.3]), np.zeros((2, 2)),
                           np.stack([np.eye(2) * 1.0, np.eye(2) * 4.0]))  # fmt: skip
    floored = GaussianMixture(np.array([0.7 * (1 - 1e-5), 0.3, 1e-5]), np.zeros((3, 2)),
                              np.stack([np.eye(2), np.eye(2) * 4.0, np.eye(2) * 200.0**2]))  # fmt: skip
    gsf = GaussianSumFilter(GsfConfig(spf=CONSISTENT))
    moved = {}
    for name, mix in (("core", core), ("floored", floored)):
        belief = gsf.initialize(Measurement(0.0, np.zeros(2), core.moment_matched(), core), 0.0)
        for k in range(1, 6):  # driving east at 10 m/s, fixes on the truth
            xy = np.array([10.0 * 0.5 * k, 0.0])
            belief = gsf.update(
                belief, Measurement(0.5 * k, xy, core.moment_matched(), mix)
            ).posterior
        far = Measurement(3.0, np.array([30.0, 370.0]), core.moment_matched(), mix)
        after = gsf.update(belief, far).posterior.summary().mean[:2]
        moved[name] = float(np.linalg.norm(after - np.array([30.0, 0.0])))
    assert moved["core"] > 50.0
    assert moved["floored"] < 1.0
