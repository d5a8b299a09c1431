"""The support flag: per-traversal fixes that disagree beyond the models, and the widening."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.error_model.base import Uncertainty
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.fit import fit_error_models, pair_offsets
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.support import (
    DEFAULT_WINNER_SHARE,
    EXTRAPOLATED,
    SUPPORTED,
    TraversalFix,
    alternatives,
    assess_support,
    inlier_evidence,
    inside_widened,
    pair_offsets_of,
    widen_gaussian,
    widen_gmm,
)
from app.domain.error_model.traversal import TraversalErrorModel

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
    lanes = [fix("sunny_1", "sunny", (0.0, -4.5)), fix("snow_1", "snow", (0.2, -4.4))]
    flagged = assess_support(WINNER, lanes, vote_weight=1.0)  # the votes widen (not the default)
    supported = assess_support(WINNER, [fix("sunny_2", "sunny", (0.1, 0.1))])
    assert widen_gaussian(g, supported) is g and widen_gmm(m, supported) is m
    # at the default vote weight (0, the folds' choice) the votes flag but do not widen
    unwidened = assess_support(WINNER, lanes)
    assert unwidened.extrapolated and unwidened.widened_by is None
    assert widen_gaussian(g, unwidened) is g and widen_gmm(m, unwidened) is m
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


# -- the inlier cue: the winner's n_kpm against its cell's own records ------------------


def _cell_records(n: int, lo: int, hi: int, seed: int = 0) -> ErrorRecords:
    rng = np.random.default_rng(seed)
    text = lambda v: np.full(n, v)  # noqa: E731
    return ErrorRecords(rng.integers(lo, hi, n), rng.normal(scale=0.6, size=(n, 2)),
                        text("night_1"), text("night_3"), text("night"), text("night"),
                        text("ok"))  # fmt: skip


LANES = (np.array([[0.0, 0.0], [0.0, 4.5], [0.0, -4.5]]), np.stack([0.3 * np.eye(2)] * 3))


@pytest.fixture(scope="module")
def night_model() -> TraversalErrorModel:
    """One night cell of 3,000 fixes at n_kpm 200-400: the inlier cue's reference."""
    return fit_error_models(_cell_records(3000, 200, 400), ErrorModelConfig())["night_1"]


def test_the_cell_stores_its_inliers_and_judges_a_fix_by_them(
    night_model: TraversalErrorModel,
) -> None:
    group = night_model.group_for("night")
    assert group == "same_condition"
    mid = inlier_evidence(night_model.data, group, 300)
    low = inlier_evidence(night_model.data, group, 90)
    assert mid is not None and low is not None
    assert mid.share == pytest.approx(0.5, abs=0.03) and not mid.below
    assert low.share == 0.0 and low.below and low.n_records == 3000 and low.n_pairs == 1
    # a cell without records of its own (no cross-condition fix was ever won) is not judged
    cross = inlier_evidence(night_model.data, night_model.group_for("sunny"), 90)
    assert cross is not None and not cross.judged and not cross.below
    assert inlier_evidence({}, group, 90) is None  # a file from before the cue


def test_fixes_of_the_cells_kind_are_flagged_at_rate_alpha() -> None:
    model = fit_error_models(_cell_records(3000, 60, 400), ErrorModelConfig())["night_1"]
    draws = np.random.default_rng(1).integers(60, 400, 4000)  # the same kind, fresh fixes
    for alpha in (0.05, 0.1):
        flags = [inlier_evidence(model.data, "same_condition", int(k), alpha).below  # type: ignore[union-attr]
                 for k in draws]  # fmt: skip
        # sd of the rate ~0.005-0.007 (the draws and the 3,000 records' quantile)
        assert np.mean(flags) == pytest.approx(alpha, abs=0.02)


def test_too_few_inliers_with_no_vote_is_flagged_and_widened_by_the_pairs(
    answers: tuple[Uncertainty, Uncertainty],
    night_model: TraversalErrorModel,
) -> None:
    g, m = answers
    weak = inlier_evidence(night_model.data, "same_condition", 90)
    strong = inlier_evidence(night_model.data, "same_condition", 300)
    flagged = assess_support(WINNER, [], inliers=weak, offsets=LANES)
    supported = assess_support(WINNER, [], inliers=strong, offsets=LANES)
    assert flagged.status == EXTRAPOLATED and flagged.widened_by == "pair_offsets"
    assert supported.status == SUPPORTED and supported.widened_by is None
    assert flagged.evidence()["inliers"]["below"] is True
    # without the map's pair offsets (a file from before them) the cue has nothing to
    # widen by and does not flag
    assert assess_support(WINNER, [], inliers=weak, offsets=None).status == SUPPORTED
    # supported fixes are answered exactly as before; flagged ones more widely
    assert widen_gaussian(g, supported) is g and widen_gmm(m, supported) is m
    wg, wm = widen_gaussian(g, flagged), widen_gmm(m, flagged)
    assert g.bounds is not None and wg.bounds is not None
    i95 = int(np.flatnonzero(np.isclose(g.levels, 0.95))[0])
    assert wg.bounds[i95] > g.bounds[i95] and wm.equivalent_radii[i95] > m.equivalent_radii[i95]
    assert np.trace(wg.covariance) > 2 * np.trace(g.covariance)
    # an error a lane away is inside the widened 0.95 regions, outside the unwidened ones
    lane_error = np.array([0.1, -4.4])
    assert inside_widened(lane_error, wg, wm)["gaussian"][i95]
    assert inside_widened(lane_error, wg, wm)["gmm"][i95]
    assert not inside_widened(lane_error, g, m)["gaussian"][i95]
    assert not inside_widened(lane_error, g, m)["gmm"][i95]


def test_votes_and_the_inlier_cue_together_keep_the_votes_shares(
    night_model: TraversalErrorModel,
) -> None:
    weak = inlier_evidence(night_model.data, "same_condition", 90)
    others = [fix("sunny_1", "sunny", (0.0, -4.5)), fix("snow_1", "snow", (0.2, -4.4))]
    s = assess_support(WINNER, others, inliers=weak, offsets=LANES, vote_weight=1.0)
    assert s.widened_by == "votes+pair_offsets"
    w0, alts = alternatives(s)
    # the winner's third: half kept (DEFAULT_WINNER_SHARE), half to the three pairs
    assert w0 == pytest.approx(DEFAULT_WINNER_SHARE / 3) and len(alts) == 2 + 3
    assert w0 + sum(w for w, _, _ in alts) == pytest.approx(1.0)
    assert [w for w, _, _ in alts[:2]] == pytest.approx([1 / 3, 1 / 3])  # each vote once


def test_pair_offsets_are_each_pairs_median_and_scatter() -> None:
    rng = np.random.default_rng(2)
    n = 400
    same = rng.normal(scale=0.3, size=(n, 2))
    lane = np.array([0.5, 4.5]) + rng.normal(scale=[1.5, 0.8], size=(n, 2))
    lane[:10] = 300.0  # wrong places do not move the offset or its scatter
    text = lambda v: np.full(2 * n, v)  # noqa: E731
    recs = ErrorRecords(np.full(2 * n, 100), np.concatenate([same, lane]),
                        np.repeat(["a", "b"], n), text("q"), text("day"), text("day"),
                        text("ok"))  # fmt: skip
    rows = {r["pair"]: r for r in pair_offsets(recs)}
    assert set(rows) == {"q->a", "q->b"}
    assert rows["q->a"]["offset"] == pytest.approx([0.0, 0.0], abs=0.05)
    assert rows["q->b"]["offset"] == pytest.approx([0.5, 4.5], abs=0.2)
    cov = np.asarray(rows["q->b"]["cov"])
    assert np.sqrt(np.diag(cov)) == pytest.approx([1.5, 0.8], rel=0.15)
    means, covs = pair_offsets_of({"pair_offsets": list(rows.values())}, np.pi / 2)  # type: ignore[misc]
    assert means[1] == pytest.approx([-4.5, 0.5], abs=0.2)  # rotated into the map frame
    assert pair_offsets(recs, min_records=n + 1) == []


# -- votes weighed by their chance of being at the right place -------------------------

WRONG = 400.0 * np.eye(2)  # wrong places spread +-20 m


def weak_vote(traversal: str, condition: str, xy: tuple[float, float], q: float) -> TraversalFix:
    """A voter that verified with few inliers: its bin's wrong-place rate is ``q``."""
    return TraversalFix(traversal, condition, np.asarray(xy, float), 25, TIGHT, q, WRONG)


def test_one_vote_tens_of_metres_off_is_a_wrong_place_not_a_lane() -> None:
    far = assess_support(WINNER, [weak_vote("sunny_1", "sunny", (2.0, 30.0), 0.2)],
                         offsets=LANES)  # fmt: skip
    lane = assess_support(WINNER, [weak_vote("sunny_1", "sunny", (0.1, -4.5), 0.2)],
                          offsets=LANES)  # fmt: skip
    # both disagree beyond the models; only the one a lane away is believed
    assert not far.votes[0].agrees and not lane.votes[0].agrees
    assert far.votes[0].right_place < 0.01 and far.status == SUPPORTED
    assert lane.votes[0].right_place > 0.99 and lane.status == EXTRAPOLATED
    assert far.evidence()["votes"][0]["right_place_probability"] < 0.01
    # with no wrong-place rate the vote counts whole, as a plain majority
    sure = TraversalFix("sunny_1", "sunny", np.array([2.0, 30.0]), 25, TIGHT)
    assert assess_support(WINNER, [sure], offsets=LANES).status == EXTRAPOLATED
    # a model file without the pair offsets: the bin's rate alone (0.8 at the right place)
    prior = assess_support(WINNER, [weak_vote("sunny_1", "sunny", (2.0, 30.0), 0.2)])
    assert prior.votes[0].right_place == pytest.approx(0.8) and prior.status == EXTRAPOLATED


def test_majority_of_right_place_votes_by_enumeration() -> None:
    from app.domain.error_model.support import SupportVote, majority_disagrees

    def vote(agrees: bool, r: float) -> SupportVote:
        return SupportVote("c", "t", 30, np.zeros(2), 0.0, agrees, TIGHT, r)

    assert majority_disagrees([]) == 0.0
    assert majority_disagrees([vote(False, 0.3)]) == pytest.approx(0.3)
    # one disagreeing (0.9) and one agreeing (0.6): only the disagreeing one valid
    assert majority_disagrees([vote(False, 0.9), vote(True, 0.6)]) == pytest.approx(0.9 * 0.4)
    # two disagreeing: either valid one is a majority when the agreeing one is not valid
    p = majority_disagrees([vote(False, 0.5), vote(False, 0.5), vote(True, 1.0)])
    assert p == pytest.approx(0.25)


def test_a_vote_widens_by_its_right_place_share() -> None:
    lane = weak_vote("sunny_1", "sunny", (0.1, -4.5), 0.2)
    half = TraversalFix("snow_1", "snow", np.array([0.2, -4.4]), 25, TIGHT, 0.0, None)
    s = assess_support(WINNER, [lane, half], offsets=LANES, vote_weight=1.0)
    assert s.widened_by == "votes"
    w0, alts = alternatives(s)
    r = s.votes[1].right_place  # sunny_1 (sorted by condition: snow, sunny)
    assert [w for w, _, _ in alts] == pytest.approx([1 / (2 + r), r / (2 + r)])
    assert w0 == pytest.approx(1.0 - (1 + r) / (2 + r))


def test_a_fix_with_few_inliers_is_widened_toward_the_pairs_that_match_as_poorly(
    night_model: TraversalErrorModel,
) -> None:
    from app.domain.error_model.support import pair_offset_weights

    rng = np.random.default_rng(3)
    n = 600
    same = rng.normal(scale=0.3, size=(n, 2))  # same lane: many inliers
    lane = np.array([0.0, 4.5]) + rng.normal(scale=0.5, size=(n, 2))  # across: 2-4x fewer
    kpm = np.concatenate([rng.integers(200, 380, n), rng.integers(50, 180, n)])
    text = lambda v: np.full(2 * n, v)  # noqa: E731
    recs = ErrorRecords(kpm, np.concatenate([same, lane]), np.repeat(["a", "b"], n), text("q"),
                        text("day"), text("day"), text("ok"))  # fmt: skip
    data = {"pair_offsets": pair_offsets(recs)}
    assert [r["pair"] for r in data["pair_offsets"]] == ["q->a", "q->b"]
    w_low, w_high = pair_offset_weights(data, 90), pair_offset_weights(data, 300)
    assert w_low is not None and w_high is not None
    assert w_low[1] == pytest.approx(1.0) and w_high[0] == pytest.approx(1.0)
    mid = pair_offset_weights(data, 190)  # between the two: both count
    assert mid is not None and 0.2 < mid[0] < 0.8
    # files from before the quantiles, or an n_kpm no pair has: every pair once
    old = {"pair_offsets": [{k: v for k, v in r.items() if k != "n_kpm_quantiles"}
                            for r in data["pair_offsets"]]}  # fmt: skip
    assert pair_offset_weights(old, 90) is None and pair_offset_weights(data, 5000) is None
    weak = inlier_evidence(night_model.data, "same_condition", 90)
    offsets = pair_offsets_of(data)
    s = assess_support(WINNER, [], inliers=weak, offsets=offsets, offset_weights=w_low)
    w0, alts = alternatives(s)
    assert w0 == pytest.approx(DEFAULT_WINNER_SHARE) and len(alts) == 1
    assert alts[0][0] == pytest.approx(1 - DEFAULT_WINNER_SHARE)
    assert alts[0][1] == pytest.approx([0.0, 4.5], abs=0.1)
    even = assess_support(WINNER, [], inliers=weak, offsets=offsets)
    half = (1 - DEFAULT_WINNER_SHARE) / 2
    assert [w for w, _, _ in alternatives(even)[1]] == pytest.approx([half, half])
    # the cell's kept share is a parameter: 0 gives it all to the pairs
    assert alternatives(replace(s, winner_share=0.0))[0] == 0.0


# -- a widening never narrows: random supports -----------------------------------------


def _random_support(rng: np.random.Generator, weak: object, kind: int) -> object:
    """Votes, pair offsets or both, at random places and scatters; some tight pairs near
    zero (the same-kind pairs) that alone would answer more narrowly than the cell."""
    from app.domain.error_model.support import Support

    p = int(rng.integers(1, 6))
    means = rng.normal(scale=rng.uniform(0.05, 6.0), size=(p, 2))
    sd = rng.uniform(0.05, 2.0, size=p)
    covs = np.stack([s**2 * np.eye(2) for s in sd])
    votes = [TraversalFix(f"v{i}", f"c{i}", rng.normal(scale=rng.uniform(1.0, 15.0), size=2),
                          30, rng.uniform(0.01, 1.0) * np.eye(2)) for i in range(int(rng.integers(1, 4)))]  # fmt: skip
    winner = TraversalFix("w", "night", np.zeros(2), 300, rng.uniform(0.01, 1.0) * np.eye(2))
    s = assess_support(winner, votes if kind != 1 else [], inliers=weak if kind else None,  # type: ignore[arg-type]
                       offsets=(means, covs), offset_weights=rng.dirichlet(np.ones(p)),
                       vote_weight=float(rng.choice([0.25, 1.0, 3.0])),
                       offset_spread_m=float(rng.choice([0.0, 0.5])))  # fmt: skip
    s = replace(s, winner_share=float(rng.choice([0.0, 0.5])))
    assert isinstance(s, Support)
    return s


def test_a_widened_region_contains_the_unwidened_one_over_many_random_supports(
    answers: tuple[Uncertainty, Uncertainty],
    night_model: TraversalErrorModel,
) -> None:
    from app.domain.error_model.contours import mixture_logpdf, sample_with_log_density
    from app.domain.error_model.support import Support

    g, m = answers
    weak = inlier_evidence(night_model.data, "same_condition", 90)
    rng = np.random.default_rng(7)
    assert g.bounds is not None and m.log_thresholds is not None and m.radial_bounds is not None
    pts, lp = sample_with_log_density(m.mixture, 4000, seed=99)  # fresh draws, not the fit's
    checked, escaped, inside_total = 0, 0, 0
    for i in range(60):
        s = _random_support(rng, weak, i % 3)
        assert isinstance(s, Support)
        if not s.extrapolated:
            continue
        checked += 1
        wg, wm = widen_gaussian(g, s, seed=i), widen_gmm(m, s, seed=i)
        assert wg.bounds is not None and wm.log_thresholds is not None
        assert np.all(wg.bounds >= g.bounds)  # every level, exactly
        assert np.all(wm.equivalent_radii >= m.equivalent_radii)
        assert wm.radial_bounds is not None and np.all(wm.radial_bounds >= m.radial_bounds)
        for u, w in ((g, wg), (m, wm)):  # R never narrower in any direction
            assert np.linalg.eigvalsh(w.covariance - u.covariance).min() >= -1e-9
        assert wg.prob_within is not None and g.prob_within is not None
        assert wg.prob_within <= g.prob_within + 1e-12
        # every fresh point of each unwidened region lies in the widened one (the contour
        # is set from other draws of the unwidened region: a point past all of them, at
        # its very edge, is the only way out)
        lw = mixture_logpdf(wm.mixture, pts)
        inside_u = lp[:, None] >= m.log_thresholds[None, :]
        inside_w = lw[:, None] >= wm.log_thresholds[None, :]
        escaped += int((inside_u & ~inside_w).sum())
        inside_total += int(inside_u.sum())
    assert checked >= 40
    assert escaped <= 1e-3 * inside_total


def test_the_widenings_parameters_scale_the_votes_and_spread_the_pairs(
    night_model: TraversalErrorModel,
) -> None:
    lane = TraversalFix("sunny_1", "sunny", np.array([0.1, -4.5]), 25, TIGHT)
    s = assess_support(WINNER, [lane], offsets=LANES, vote_weight=0.5)
    w0, alts = alternatives(s)
    assert [w for w, _, _ in alts] == pytest.approx([0.5 / 1.5]) and w0 == pytest.approx(2 / 3)
    none = assess_support(WINNER, [lane], offsets=LANES, vote_weight=0.0)
    assert none.extrapolated and alternatives(none) == (1.0, [])  # flagged, not widened
    weak = inlier_evidence(night_model.data, "same_condition", 90)
    spread = assess_support(WINNER, [], inliers=weak, offsets=LANES, offset_spread_m=1.0)
    _, alts = alternatives(spread)
    assert np.stack([c for _, _, c in alts]) == pytest.approx(LANES[1] + np.eye(2))
