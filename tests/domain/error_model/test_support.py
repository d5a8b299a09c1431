"""The support flag: per-traversal fixes that disagree beyond the models, and the widening."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.base import Uncertainty
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.fit import fit_error_models
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.support import (
    EXTRAPOLATED,
    SUPPORTED,
    TraversalFix,
    assess_support,
    inside_widened,
    widen_gaussian,
    widen_gmm,
)

TIGHT = 0.25 * np.eye(2)  # a fix known to +-0.5 m


def fix(traversal: str, condition: str, xy: tuple[float, float], n_kpm: int = 200) -> TraversalFix:
    return TraversalFix(traversal, condition, np.asarray(xy, float), n_kpm, TIGHT)


WINNER = fix("night_1", "night", (0.0, 0.0), 300)


def test_agreeing_conditions_support_the_winner() -> None:
    others = [fix("night_3", "night", (0.2, 4.5)), fix("sunny_2", "sunny", (0.3, -0.2)),
              fix("snow_2", "snow", (-0.1, 0.4))]  # fmt: skip
    s = assess_support(WINNER, others)
    assert s.status == SUPPORTED and len(s.votes) == 2  # the winner's condition does not vote
    assert all(v.agrees for v in s.votes)
    assert s.evidence()["disagreeing"] == 0


def test_the_other_conditions_in_another_lane_flag_it() -> None:
    # sunny and snow both say 4.5 m to the side, far beyond two 0.5 m fixes
    others = [fix("sunny_1", "sunny", (0.1, -4.5), 60), fix("sunny_2", "sunny", (0.0, 0.2), 40),
              fix("snow_1", "snow", (0.3, -4.4), 50)]  # fmt: skip
    s = assess_support(WINNER, others)
    assert s.status == EXTRAPOLATED
    assert [v.traversal for v in s.votes] == ["snow_1", "sunny_1"]  # each condition's best
    ev = s.evidence()
    assert ev["disagreeing"] == 2 and ev["voting_conditions"] == 2
    assert ev["votes"][0]["distance_m"] == pytest.approx(np.hypot(0.3, -4.4))


def test_a_split_vote_or_no_vote_is_supported() -> None:
    split = [fix("sunny_1", "sunny", (0.0, -4.5)), fix("snow_2", "snow", (0.1, 0.1))]
    assert assess_support(WINNER, split).status == SUPPORTED
    alone = assess_support(WINNER, [fix("night_3", "night", (0.0, 4.0))])
    assert alone.status == SUPPORTED and not alone.votes
    assert "nothing to compare" in alone.evidence()["summary"]


@pytest.fixture(scope="module")
def answers() -> tuple[Uncertainty, Uncertainty]:
    rng = np.random.default_rng(0)
    n = 3000
    err = rng.normal(scale=0.6, size=(n, 2))
    text = lambda v: np.full(n, v)  # noqa: E731
    recs = ErrorRecords(rng.integers(100, 400, n), err, text("night_1"), text("q"),
                        text("night"), text("night"), text("ok"))  # fmt: skip
    model = fit_error_models(recs, ErrorModelConfig(grouping=None))["night_1"]
    return (model.predict(250, 0.3, kind="gaussian", radius=2.0),
            model.predict(250, 0.3, kind="gmm", radius=2.0))  # fmt: skip


def test_a_flagged_fix_gets_a_wider_region_and_a_supported_one_none(
    answers: tuple[Uncertainty, Uncertainty],
) -> None:
    g, m = answers
    flagged = assess_support(WINNER, [fix("sunny_1", "sunny", (0.0, -4.5)),
                                      fix("snow_1", "snow", (0.2, -4.4))])  # fmt: skip
    supported = assess_support(WINNER, [fix("sunny_2", "sunny", (0.1, 0.1))])
    assert widen_gaussian(g, supported) is g and widen_gmm(m, supported) is m
    wg, wm = widen_gaussian(g, flagged), widen_gmm(m, flagged)
    assert g.bounds is not None and wg.bounds is not None
    assert np.all(wg.bounds >= g.bounds - 1e-9) and wg.bounds[-1] > 2 * g.bounds[-1]
    assert np.trace(wg.covariance) > 2 * np.trace(g.covariance)
    # from the median region on (the levels clients use): at the lowest levels the
    # densest spot can be a tight alternative, a smaller region than the winner's
    upper = g.levels >= 0.5
    assert np.all(wm.equivalent_radii[upper] > m.equivalent_radii[upper])
    assert wm.mixture.n_components == m.mixture.n_components + 2
    assert wg.prob_within is not None and g.prob_within is not None
    assert wg.prob_within < g.prob_within  # more of the mass is out at 4.5 m
    # the error the other conditions point to (the winner is 4.5 m off) is inside the
    # widened 0.95 regions and outside the unwidened ones
    truth_error = np.array([0.0, 4.45])
    i95 = int(np.flatnonzero(np.isclose(g.levels, 0.95))[0])
    assert inside_widened(truth_error, wg, wm)["gaussian"][i95]
    assert inside_widened(truth_error, wg, wm)["gmm"][i95]
    assert not inside_widened(truth_error, g, m)["gaussian"][i95]
    assert not inside_widened(truth_error, g, m)["gmm"][i95]
