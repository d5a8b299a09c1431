"""The product GSF: an error mixture's component means carried as persistent error.

A map's GMM cells hold the offsets between its own traversals (lanes, alignment) as
component means. A new vehicle's offset need not be one of them, and it persists along
the drive: as separate hypotheses, the GSF's weights pick one of them and the track
follows a shifted component (the demo map, docs/filters.md). Centred, the components
differ only in width and their means' spread is carried beside the state.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.domain.filters.config import GsfConfig, SpfConfig
from app.domain.filters.credibility import belief_position, credible_level
from app.domain.filters.gsf import GaussianSumFilter, centred_error
from app.domain.filters.state import GsfBelief
from app.domain.types import Gaussian, GaussianMixture, Measurement, rotation

from ._sim import initial_truth, random_spd, sample_psd, step_truth

# a cell of lane offsets (ego frame: x along, y across): two lanes 3.5 m either side
# and the narrow right-lane mode, plus a broad component
LANES = GaussianMixture(
    np.array([0.35, 0.35, 0.2, 0.1]),
    np.array([[0.0, 3.5], [0.0, -3.5], [0.0, 0.0], [0.0, 0.0]]),
    np.stack([np.diag([0.6, 0.3]), np.diag([0.6, 0.3]), np.diag([0.6, 0.3]), 16.0 * np.eye(2)]),
)


def second_moment(mix: GaussianMixture) -> np.ndarray:
    return np.einsum("l,li,lj->ij", mix.weights, mix.means, mix.means) + np.einsum(
        "l,lij->ij", mix.weights, mix.covs
    )


def lane_fix(t: float, xy: np.ndarray, heading: float, offset: np.ndarray,
             rng: np.random.Generator, rho: float) -> Measurement:  # fmt: skip
    """A fix whose error is a persistent ``offset`` (ego frame) plus narrow noise; its
    error model is LANES rotated into the map frame."""
    R = rotation(heading)
    mix = GaussianMixture(LANES.weights, LANES.means @ R.T,
                          np.einsum("ij,kjl,ml->kim", R, LANES.covs, R))  # fmt: skip
    err = R @ offset + sample_psd(rng, R @ np.diag([0.3, 0.15]) @ R.T)
    return Measurement(t, xy + err, Gaussian(np.zeros(2), second_moment(mix)), mix,
                       persistent_fraction=rho, heading=heading)  # fmt: skip


def test_centring_keeps_the_fix_second_moment_and_zero_means(rng) -> None:
    for rho in (0.0, 0.4):
        m = lane_fix(0.0, np.zeros(2), 0.7, np.zeros(2), rng, rho)
        white, bias = centred_error(m)
        assert np.all(white.means == 0.0)
        np.testing.assert_allclose(white.covs, (1.0 - rho) * m.error_mixture.covs, rtol=1e-12)
        # white second moment + persistent part = the model's second moment about zero
        np.testing.assert_allclose(second_moment(white) + bias, m.error.cov, rtol=1e-10)
        assert np.all(np.linalg.eigvalsh(bias) > 0.0)
        # the lane means lie on a line, so at rho = 0 the carried part is rank one: a
        # belief carrying it still passes the stored state's PSD check
        gsf = GaussianSumFilter(GsfConfig(centre_mixture=True))
        b = gsf.initialize(m, 0.7)
        assert GsfBelief.from_dict(json.loads(json.dumps(b.to_dict()))).to_dict() == b.to_dict()


def test_a_mixture_without_offsets_is_centred_as_it_was(rng) -> None:
    mix = GaussianMixture(np.array([0.7, 0.3]), np.zeros((2, 2)),
                          np.stack([random_spd(rng, 2), random_spd(rng, 2, 9.0)]))  # fmt: skip
    m = Measurement(0.0, np.zeros(2), mix.moment_matched(), mix)
    white, bias = centred_error(m)
    assert bias is None
    np.testing.assert_array_equal(white.covs, mix.covs)


def drive(rng, centre: bool, offsets: np.ndarray, rho: float = 0.5):
    """Per step after the first 20: the posterior mean's error, the fix's, and the
    truth's credible level, for fixes whose persistent offsets (ego frame) are given."""
    config = SpfConfig()
    gsf = GaussianSumFilter(GsfConfig(spf=config, centre_mixture=centre))
    truth, heading = initial_truth(rng, config)
    b = gsf.initialize(lane_fix(0.0, truth[:2], heading, offsets[0], rng, rho), heading)
    errs, fixes, levels = [], [], []
    for k in range(1, len(offsets)):
        truth = step_truth(rng, truth, 0.5, config)
        m = lane_fix(0.5 * k, truth[:2], float(truth[2]), offsets[k], rng, rho)
        b = gsf.update(b, m).posterior
        pos = belief_position(b)
        errs.append(float(np.linalg.norm(pos.moment_matched().mean - truth[:2])))
        fixes.append(float(np.linalg.norm(m.position - truth[:2])))
        levels.append(float(credible_level(pos, truth[:2], n_samples=500)[0]))
    return np.array(errs[20:]), np.array(fixes[20:]), np.array(levels[20:])


N = 80
# a vehicle's own offsets (ego frame), none of them the cell's lane offsets: constant
# on the other side of the map's lanes, a stretch that changes lane partner halfway,
# and an AR(1) drift (sd 1.5 m, lag-1 correlation 0.98)
OFFSETS = {
    "other side": lambda rng: np.tile([0.0, -1.3], (N, 1)),
    "partner changes": lambda rng: np.array([[0.0, 2.2]] * (N // 2) + [[0.0, -0.5]] * (N // 2)),
    "drift": lambda rng: np.c_[np.zeros(N), np.cumsum(np.r_[
        rng.normal(0, 1.5), rng.normal(0, 1.5 * np.sqrt(1 - 0.98**2), N - 1)])],
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(OFFSETS))
def test_the_centred_gsf_is_not_worse_than_its_fixes(case: str) -> None:
    # Over seeds 1-3 x 6 drives the ratio of the posterior's mean error to the fixes'
    # was 0.95-1.00 (mean 0.97, sd 0.017); the paper's GSF (components as offset
    # hypotheses) 0.86-1.14 on the same drives: it follows a lane the vehicle is not
    # in. 2 seeds x 4 drives pooled; 1.05 sits > 3 sd over the centred ratio.
    errs, fixes, levels = [], [], []
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        for _ in range(4):
            e, f, lv = drive(rng, True, OFFSETS[case](rng))
            errs.append(e)
            fixes.append(f)
            levels.append(lv)
    assert np.mean(np.concatenate(errs)) < 1.05 * np.mean(np.concatenate(fixes))
    # the carried spread of the lanes (3.5 m) covers these offsets
    assert np.mean(np.concatenate(levels) <= 0.95) > 0.9


def test_a_session_stored_before_the_centred_mixture_keeps_the_paper_update() -> None:
    d = GsfConfig(centre_mixture=True).to_dict()
    assert GsfConfig.from_dict(d).centre_mixture is True
    del d["centre_mixture"]  # a GsfConfig stored by an earlier release
    assert GsfConfig.from_dict(d).centre_mixture is False
