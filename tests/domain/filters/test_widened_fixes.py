"""An extrapolated fix's widened Gaussian as hypotheses: the SPF weighs them (PDA) instead of
fusing one R as wide as their spread (``Measurement.error_hypotheses``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.filters.spf import SigmaPointFilter
from app.domain.types import Gaussian, GaussianMixture, Measurement

R = np.diag([1.0, 0.5])
ALT = np.array([0.0, 6.0])  # a disagreeing condition's fix 6 m to the side


def widened() -> GaussianMixture:
    """The winner N(0, R) with weight 2/3 and the disagreeing fix's error -d with 1/3."""
    return GaussianMixture(np.array([2 / 3, 1 / 3]), np.stack([np.zeros(2), -ALT]),
                           np.stack([R, R]))  # fmt: skip


def second_moment(mix: GaussianMixture) -> np.ndarray:
    return np.einsum(
        "k,kij->ij", mix.weights, mix.covs + np.einsum("ki,kj->kij", mix.means, mix.means)
    )


def fix(t: float, xy, hypotheses: GaussianMixture | None = None) -> Measurement:
    cov = R if hypotheses is None else second_moment(hypotheses)
    return Measurement(t, np.asarray(xy, float), Gaussian(np.zeros(2), cov),
                       error_hypotheses=hypotheses)  # fmt: skip


@pytest.fixture
def track():
    spf = SigmaPointFilter()
    b = spf.initialize(fix(0.0, [0.0, 0.0]), 0.0)
    for k in range(1, 8):
        b = spf.update(b, fix(0.5 * k, [5.0 * k, 0.0])).posterior
    return spf, b


def test_a_widened_fix_the_winner_explains_is_fused_nearly_as_the_winner(track) -> None:
    spf, b = track
    z = [40.0, 1.5]  # 1.5 m off the track's line: the winner's noise explains it
    hyp = spf.update(b, fix(4.0, z, widened()))
    winner = spf.update(b, fix(4.0, z))
    one_r = spf.update(b, replace(fix(4.0, z, widened()), error_hypotheses=None))
    y = lambda u: u.posterior.state.mean[1]  # noqa: E731
    # the hypotheses' update moves the state most of the way the winner's own R does;
    # the second moment's R (spread 6 m) barely moves it
    assert y(hyp) > 0.8 * y(winner)
    assert y(one_r) < 0.5 * y(winner)
    assert hyp.nis == pytest.approx(one_r.nis)  # the gate tests the second moment's
    np.linalg.cholesky(hyp.posterior.state.cov)


def test_a_widened_fix_whose_alternative_explains_it_moves_the_track_to_it(track) -> None:
    spf, b = track
    # the fix sits 6 m off, where the disagreeing condition puts the truth: the truth is
    # the fix minus the alternative's error (-6 m), i.e. on the track's line
    hyp = spf.update(b, fix(4.0, [40.0, -6.0], widened()))
    prior = spf.predict(b, 4.0)
    assert abs(hyp.posterior.state.mean[1] - prior.state.mean[1]) < 1.0
    one = spf.update(b, fix(4.0, [40.0, -6.0]))
    assert one.posterior.state.mean[1] < -3.0  # the winner's R alone follows it


def test_one_hypothesis_is_the_plain_update(track) -> None:
    spf, b = track
    single = GaussianMixture(np.ones(1), np.zeros((1, 2)), R[None])
    a = spf.update(b, fix(4.0, [40.3, 0.4], single))
    c = spf.update(b, fix(4.0, [40.3, 0.4]))
    np.testing.assert_allclose(a.posterior.state.mean, c.posterior.state.mean, atol=1e-9)
    np.testing.assert_allclose(a.posterior.state.cov, c.posterior.state.cov, atol=1e-9)
