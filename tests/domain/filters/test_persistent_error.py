"""Fixes whose error persists: the filters carry it instead of averaging it away."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.domain.filters.config import SpfConfig
from app.domain.filters.credibility import belief_position, credible_level
from app.domain.filters.gsf import GaussianSumFilter
from app.domain.filters.spf import SigmaPointFilter
from app.domain.filters.state import GsfBelief, SpfBelief
from app.domain.types import Gaussian, GaussianMixture, Measurement

from ._sim import initial_truth, sample_psd, step_truth

R = np.array([[1.0, 0.3], [0.3, 0.6]])


def biased_runs(rng, filt, config: SpfConfig, rho: float, rho_told: float, runs: int, n: int):
    """Credible levels of the truth at the last step of ``runs`` tracks whose fix error
    is a per-track constant offset (covariance rho * R) plus white noise ((1 - rho) R)."""
    levels = []
    for _ in range(runs):
        truth, heading = initial_truth(rng, config)
        bias = sample_psd(rng, rho * R)

        def fix(t: float, xy: np.ndarray, bias: np.ndarray = bias) -> Measurement:
            err = bias + sample_psd(rng, (1 - rho) * R)
            mix = GaussianMixture.single(Gaussian(np.zeros(2), R))
            return Measurement(t, xy + err, Gaussian(np.zeros(2), R), mix,
                               persistent_fraction=rho_told)  # fmt: skip

        b = filt.initialize(fix(0.0, truth[:2]), heading)
        for k in range(1, n):
            truth = step_truth(rng, truth, 0.5, config)
            b = filt.update(b, fix(0.5 * k, truth[:2])).posterior
        levels.append(float(credible_level(belief_position(b), truth[:2], n_samples=2000)[0]))
    return np.array(levels)


@pytest.mark.parametrize("kind", ["spf", "gsf"])
def test_a_persistent_offset_is_credible_only_when_carried(rng, kind: str) -> None:
    config = SpfConfig()
    filt = SigmaPointFilter(config) if kind == "spf" else GaussianSumFilter()
    told = biased_runs(rng, filt, config, rho=0.8, rho_told=0.8, runs=300, n=25)
    naive = biased_runs(rng, filt, config, rho=0.8, rho_told=0.0, runs=600, n=25)
    # Each bound sits >= 3 standard deviations from the statistic's mean over seeds
    # (SPF, seeds 0-5 at 300 tracks, mean +- sd: told 0.95-coverage 0.946 +- 0.013, so
    # 0.90 is 3.5 under and 0.995 3.8 over; 0.68-coverage 0.706 +- 0.010, 0.60 / 0.79
    # far off; naive 0.818 +- 0.019, another machine measured 0.79-0.81 at seed 0; with
    # 600 naive tracks its sd is ~0.014, so 0.88 is 4.5 over it). The GSF here is fed
    # one-component mixtures, so it is the SPF (test_gsf.py: one-component GSF equals
    # the SPF to 1e-8) up to its region's Monte Carlo threshold (2000 draws: a level's
    # error ~0.005, under half an sd of these statistics): the same margins hold.
    assert 0.90 < np.mean(told <= 0.95) < 0.995
    assert 0.60 < np.mean(told <= 0.68) < 0.79
    # averaging the offset away is overconfident
    assert np.mean(naive <= 0.95) < 0.88


def test_zero_persistence_changes_nothing(rng) -> None:
    spf = SigmaPointFilter()
    m0 = Measurement(0.0, np.array([1.0, 2.0]), Gaussian(np.zeros(2), R))
    m1 = Measurement(0.7, np.array([1.5, 2.2]), Gaussian(np.zeros(2), R))
    b = spf.update(spf.initialize(m0, 0.3), m1).posterior
    assert b.bias_cov is None and b.summary() is b.state


def test_bias_is_carried_through_predict_and_replaced_by_the_next_fix() -> None:
    spf = SigmaPointFilter()
    m0 = Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), R), persistent_fraction=0.5)
    b0 = spf.initialize(m0, 0.0)
    np.testing.assert_allclose(b0.bias_cov, 0.5 * R)
    # the state holds the white half; the reported position holds both halves
    np.testing.assert_allclose(b0.state.cov[:2, :2], 0.5 * R, atol=1e-8)
    np.testing.assert_allclose(belief_position(b0).cov, R, atol=1e-8)
    b1 = spf.predict(b0, 2.0)
    np.testing.assert_allclose(b1.bias_cov, 0.5 * R)
    m2 = Measurement(2.5, np.ones(2), Gaussian(np.zeros(2), 4 * R), persistent_fraction=0.25)
    np.testing.assert_allclose(spf.update(b1, m2).posterior.bias_cov, R)


def test_beliefs_with_bias_round_trip_exactly(rng) -> None:
    m = Measurement(0.0, np.array([3.0, -1.0]), Gaussian(np.zeros(2), R), persistent_fraction=0.3)
    for filt, cls in ((SigmaPointFilter(), SpfBelief), (GaussianSumFilter(), GsfBelief)):
        b = filt.initialize(m, 1.0)
        back = cls.from_dict(json.loads(json.dumps(b.to_dict())))
        assert back.bias_cov.tobytes() == b.bias_cov.tobytes()
        assert back.summary().cov.tobytes() == b.summary().cov.tobytes()


@pytest.mark.parametrize("rho", [-0.1, 1.0, float("nan")])
def test_persistent_fraction_outside_0_1_is_refused(rho: float) -> None:
    with pytest.raises(ValueError, match="persistent_fraction"):
        Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), R), persistent_fraction=rho)


def test_broken_bias_in_a_stored_belief_is_refused() -> None:
    b = SigmaPointFilter().initialize(
        Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), R), persistent_fraction=0.3), 0.0
    )
    d = b.to_dict()
    d["bias_cov"] = [[1.0, 0.0], [0.0, -1.0]]
    from app.domain.filters.config import FilterStateError

    with pytest.raises(FilterStateError, match="bias_cov"):
        SpfBelief.from_dict(d)
