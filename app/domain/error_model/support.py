"""Is a fix of a kind the map has seen? The per-traversal fixes' agreement, at query time.

A query is matched against every traversal of the map, so besides the winner there is
one best verified fix per traversal. When the map holds a traversal of the query's
lane and condition, that traversal wins and the other conditions' best fixes (each from
the traversal of that condition that matched best, which tends to be the one of the
query's lane) land where the winner does, within what their models predict. When it
holds none (a night vehicle in the lane no night traversal drove), the winner is a
traversal of the other lane, metres off, while the other conditions' best fixes sit in
the query's lane: they disagree with the winner by more than the models allow.

**Cue.** For every condition other than the winner's with a verified fix, its best fix
(most inliers) votes: the offset d = p_best - p_winner against the two fixes' model
covariances, ``m2 = d^T (C_w + C_b)^-1 d`` (both errors about the query's true
position, taken independent, which over-states the spread of d: they share the query's
own misalignment). A vote *disagrees* when m2 exceeds the chi-square quantile of
``level`` (2 dof). A voter's fix can itself be a wrong place: at night the only vote is
often a day or snow traversal verified with 24-40 inliers, tens to hundreds of metres
off, and one such vote was a majority of one (fleet bundle: 11-14 % of three night
drives flagged by it, widened to 120-138 m). So each vote counts by the probability
that its fix is at the right place (:func:`right_place_probability`): the prior is its
n_kpm bin's wrong-place rate (``Uncertainty.wrong_place_prob``), the likelihoods are
its offset under the map's between-pair offsets (a lane or a misalignment away, or
agreeing) and under the wrong-place spread. The fix is ``extrapolated`` when it is more
likely than not that more of the right-place votes disagree than agree
(:func:`majority_disagrees`; with every vote sure, the plain majority), else
``supported``; no vote (one condition verified) is ``supported`` with that said in the
evidence. No ground truth is used, and nothing is tuned: 1/2 is "more likely than not".

**Widening** (:func:`widen_gaussian`, :func:`widen_gmm`). An extrapolated fix's error
is, with the evidence at hand, either the winner's model (the winner is right) or the
offset to a disagreeing condition's fix (that condition is right). The winner counts
once and each vote ``vote_weight`` times its right-place probability r: with
N = 1 + k sum r over the n votes, each disagreeing fix gets k r / N, a component at
error -d with that fix's model covariance, and the winner the rest (k = 1, all votes
sure: 1 / (n + 1) each). The served region is never narrower than the unwidened one:
the Gaussian's bound at c is the larger of the mixture's c-quantile of ||delta|| and
the unwidened bound (the union of the two discs), the GMM's region at c the widened
mixture's density contour low enough to hold both its own c-HDR and the whole
unwidened region; either still holds at least c of the mixture. A supported fix is
returned unchanged. The three design parameters, ``vote_weight`` (how much a vote
counts against the winner), ``offset_spread_m`` and ``winner_share`` (below), trade the
flagged fixes' width against the coverage where the map lacks the kind; they are chosen
leave-one-fold-out by ``bench/support_flag.py`` (:data:`DEFAULT_VOTE_WEIGHT`,
:data:`DEFAULT_OFFSET_SPREAD_M`, :data:`DEFAULT_WINNER_SHARE`).
The folds chose vote weight 0: a fix flagged by the votes alone is flagged (the client
may ask ``no_fix``) but answered as unflagged; the inlier cue's fixes are widened.

**Second cue: the winner's inliers against its cell's own records** (:class:`InlierEvidence`).
The votes need another condition to verify the query, and at night almost none does
(1-15 % of a night query's frames verify against a day or snow traversal on the fleet
bundle): a night fix in the lane no night traversal drove has nothing to be compared
with, and its cell, fitted on same-lane fixes, answers +-2 m for an 8 m error. What it
does show is its inliers: a traversal of another lane matches with 2-4x fewer (fleet
bundle, pair runs: same condition, same lane 199-375 at the 10-90 %; other lane
48-186). So the fix is also judged against the records its own cell (traversal, group)
was fitted on (``data["n_kpm_support"]``, written by ``fit.py``): ``share`` = the share of
them with at most the fix's n_kpm. A fix of a kind the cell holds is one more draw of
those records, so ``share < alpha`` happens at rate alpha for it: alpha is the
false-flag rate where the map has the kind, to be chosen by cross-validation over
the leave-one-out folds (``bench/support_flag.py --alphas``; :data:`DEFAULT_INLIER_ALPHA`).
Only fewer inliers count (more than the cell has seen is a better match, not another
kind), and a cell with fewer than :data:`MIN_EVIDENCE_RECORDS` own fixes is not judged
(its answer is already borrowed across traversals). Such a fix's own answer has no
evidence behind it, so its share of the widening goes to the map's **between-pair offsets**
(``data["pair_offsets"]``: every (query, database) traversal pair of the map's records,
its median error and its scatter about it; same-kind pairs near zero, cross-lane ones
metres out and more scattered), each pair by how much the fix is like it by its inliers
(:func:`pair_offset_weights`: the density of the fix's n_kpm under the pair's own n_kpm
distribution, stored as quantiles; a fix with too few inliers for its cell's kind is
like the pairs that match that poorly, mostly across a lane, not the same-kind pairs
near zero; with no quantiles stored each pair counts once); each stored pair's offset
is one draw of its kind's, so its scatter is widened by ``offset_spread_m`` (sd, m,
isotropic: how far a new pair's offset lies from a stored one), and the cell keeps
``winner_share`` of the fix's weight (the flag may be a false one: 0 would give the
pairs all of it). Disagreeing votes, when there are any, keep their shares as above.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from app.domain.error_model.base import Uncertainty
from app.domain.error_model.contours import (
    hdr_areas,
    mixture_logpdf,
    sample_mixture,
    sample_with_log_density,
)
from app.domain.types import FloatArray, GaussianMixture, rotation

SUPPORTED, EXTRAPOLATED = "supported", "extrapolated"
SUPPORT_STATUSES = (SUPPORTED, EXTRAPOLATED)
#: the votes' level: chosen by the leave-one-fold-out rule over the fleet bundle's 9
#: folds (``bench/support_flag.py --levels 0.99,0.997,0.999``: every fold's other eight
#: choose 0.99; docs/error_models.md)
DEFAULT_SUPPORT_LEVEL = 0.99
#: the inlier cue's false-flag rate where the map has the fix's kind (module doc). 0.05:
#: half the 10 % the flag may cost there, set in advance. The leave-one-fold-out choice
#: (``bench/support_flag.py --alphas``, docs/error_models.md) picks 0.1 in 8 of 9 folds,
#: which flags up to 21.1 % of a fleet drive the folds do not see (0.05: <= 10.0 %)
DEFAULT_INLIER_ALPHA = 0.05
MIN_EVIDENCE_RECORDS = 50  # own fixes a cell needs before the inlier cue judges by it
EVIDENCE_QUANTILES = 101  # n_kpm quantiles stored per cell (0, 1, ..., 100 %)
WIDEN_SAMPLES = 4000
WIDEN_HDR_SAMPLES = 20_000  # draws behind a widened GMM's regions
#: the widening's two design parameters (module doc, "Widening"), the choice of the
#: leave-one-fold-out rule (``bench.support_flag.choose_widening``) over the fleet
#: bundle's 9 folds from vote weights 0 / 0.5 / 1 x spreads 0 / 1 / 2 m (``bench/
#: support_flag.py --vote-weights 0,0.5,1 --offset-spreads 0,1,2``, then ``--winner-shares``
#: below; docs/error_models.md): all nine choose (0, 1 m, 0.5), and each fold's other
#: eight choose it too, but night_2's (whose eight have no fold that the spread or the
#: share changes: (0, 0, 0)). A vote weight above 0 buys no coverage on the no-partner
#: folds (their cells already hold 0.99 at 0.95 there) and widens the flags on partner
#: folds 3-6x, so the votes flag without widening
DEFAULT_VOTE_WEIGHT = 0.0
DEFAULT_OFFSET_SPREAD_M = 1.0
#: the share of an inlier-flagged fix's weight its own cell keeps (the rest goes to the
#: map's pairs): the same rule over 0 / 0.25 / 0.5 / 0.75 at (0, 1 m) (``--winner-shares``)
#: picks 0.5 in 8 folds and over all nine (night_2's eight: 0, nothing else they hold
#: moves with it); 0.75 leaves night_2 at 0.78 (Gaussian)
DEFAULT_WINNER_SHARE = 0.5


@dataclass(frozen=True, slots=True)
class InlierEvidence:
    """The winner's n_kpm against its cell's own fitting records (module doc).

    share: fraction of the cell's own records with n_kpm <= the fix's; n_records, n_pairs:
    how many own records (from how many traversal pairs) that share is taken over."""

    n_kpm: int
    group: str
    share: float
    n_records: int
    n_pairs: int
    alpha: float

    @property
    def judged(self) -> bool:
        return self.n_records >= MIN_EVIDENCE_RECORDS

    @property
    def below(self) -> bool:
        """Fewer inliers than all but ``alpha`` of the cell's own records."""
        return self.judged and self.share < self.alpha

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_kpm": int(self.n_kpm),
            "group": self.group,
            "share_at_or_below": float(self.share),
            "cell_records": int(self.n_records),
            "cell_pairs": int(self.n_pairs),
            "alpha": float(self.alpha),
            "judged": bool(self.judged),
            "below": bool(self.below),
        }


def n_kpm_support(n_kpm: FloatArray, pairs: Sequence[str] | FloatArray) -> dict[str, Any]:
    """What a cell stores for the inlier cue: quantiles of its own records' n_kpm."""
    k = np.asarray(n_kpm, float)
    if k.size == 0:
        return {"n": 0, "pairs": 0, "quantiles": []}
    q = np.quantile(k, np.linspace(0.0, 1.0, EVIDENCE_QUANTILES))
    return {"n": int(k.size), "pairs": int(np.unique(np.asarray(pairs)).size),
            "quantiles": [float(v) for v in q]}  # fmt: skip


def inlier_evidence(
    data: Mapping[str, Any], group: str | None, n_kpm: int, alpha: float = DEFAULT_INLIER_ALPHA
) -> InlierEvidence | None:
    """The inlier cue of a fix of ``n_kpm`` in the cell ``group`` of a model whose file
    ``data`` holds ``n_kpm_support`` (None: a file from before it)."""
    cells = data.get("n_kpm_support")
    label = group or "*"
    if not isinstance(cells, Mapping):
        return None
    cell = cells.get(label)
    if not isinstance(cell, Mapping):  # no record of the group: nothing to judge by
        return InlierEvidence(int(n_kpm), label, 1.0, 0, 0, alpha)
    q = np.asarray(cell.get("quantiles") or [], float)
    if q.size < 2:
        return InlierEvidence(int(n_kpm), label, 1.0, int(cell.get("n", 0)), 0, alpha)
    probs = np.linspace(0.0, 1.0, q.size)
    # share of records <= n_kpm: the last quantile level whose value is <= n_kpm
    share = float(probs[q <= n_kpm].max()) if np.any(q <= n_kpm) else 0.0
    return InlierEvidence(int(n_kpm), label, share, int(cell["n"]), int(cell.get("pairs", 0)),
                          alpha)  # fmt: skip


def pair_offsets_of(
    data: Mapping[str, Any], heading: float = 0.0
) -> tuple[FloatArray, FloatArray] | None:
    """The map's between-pair offsets stored with a model (``fit.pair_offsets``, ego
    frame): (means (P, 2), covariances (P, 2, 2)) rotated into the frame of ``heading``
    (0: the ego frame itself); None when absent."""
    rows = data.get("pair_offsets")
    if not rows:
        return None
    r = rotation(heading)
    means = np.array([r @ np.asarray(x["offset"], float) for x in rows])
    covs = np.array([r @ np.asarray(x["cov"], float) @ r.T for x in rows])
    return means, covs


def pair_offset_weights(data: Mapping[str, Any], n_kpm: int) -> FloatArray | None:
    """How much each of the map's pairs (``data["pair_offsets"]``, same order) is like a
    fix of ``n_kpm`` inliers: its density at n_kpm under the pair's own n_kpm
    distribution (piecewise-linear CDF through its stored quantiles, taken over
    +-max(2, n_kpm / 10) inliers), normalised; each pair counts once a priori. A fix
    with few inliers for its cell is like the pairs that match as poorly (another lane
    or condition), not like the cell's own kind. None: no quantiles stored (a file from
    before them) or no pair has mass there (the caller counts every pair once)."""
    rows = data.get("pair_offsets")
    if not rows or any("n_kpm_quantiles" not in r for r in rows):
        return None
    h = max(2.0, 0.1 * float(n_kpm))
    dens = []
    for r in rows:
        q = np.asarray(r["n_kpm_quantiles"], float)
        q = q + 1e-9 * np.arange(q.size)  # ties (integer counts): strictly increasing
        probs = np.linspace(0.0, 1.0, q.size)
        f = np.interp([n_kpm - h, n_kpm + h], q, probs, left=0.0, right=1.0)
        dens.append(float(f[1] - f[0]) / (2.0 * h))
    w = np.asarray(dens)
    return w / w.sum() if w.sum() > 0.0 else None


@dataclass(frozen=True, slots=True)
class TraversalFix:
    """One traversal's best verified fix for the query, with its model's covariance.

    xy (2,) map frame; covariance (2, 2) map frame, the Gaussian model's for this
    traversal, n_kpm and group."""

    traversal: str
    condition: str
    xy: FloatArray
    n_kpm: int
    covariance: FloatArray
    # the model's chance that a fix of this n_kpm is a wrong place, and such errors'
    # covariance (``Uncertainty.wrong_place_prob`` / ``wrong_place_cov``); 0 / None: none
    wrong_place_prob: float = 0.0
    wrong_place_cov: FloatArray | None = None


@dataclass(frozen=True, slots=True)
class SupportVote:
    """One condition's best fix against the winner: offset (2,) map frame, m2, agrees;
    ``right_place`` the probability that the voter's fix is at the right place
    (:func:`right_place_probability`), 1 when its model knows no wrong places."""

    condition: str
    traversal: str
    n_kpm: int
    offset: FloatArray
    mahalanobis2: float
    agrees: bool
    covariance: FloatArray
    right_place: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "condition": self.condition,
            "traversal": self.traversal,
            "n_kpm": self.n_kpm,
            "offset_m": [float(v) for v in self.offset],
            "distance_m": float(np.hypot(*self.offset)),
            "mahalanobis2": float(self.mahalanobis2),
            "agrees": bool(self.agrees),
            "right_place_probability": float(self.right_place),
        }


@dataclass(frozen=True, slots=True)
class Support:
    """The verdict: status, the votes behind it and the level they were judged at."""

    status: str
    votes: tuple[SupportVote, ...]
    level: float
    winner: str = ""
    inliers: InlierEvidence | None = None
    # the map's between-pair offsets (means (P, 2), covariances (P, 2, 2)), answer's frame
    offsets: tuple[FloatArray, FloatArray] | None = None
    # (P,) how much the winner is like each pair by its inliers (pair_offset_weights)
    offset_weights: FloatArray | None = None
    # the widening's design parameters (module doc): how much a disagreeing vote counts
    # against the winner, and the sd (m) a new pair's offset has about a stored one
    vote_weight: float = DEFAULT_VOTE_WEIGHT
    offset_spread_m: float = DEFAULT_OFFSET_SPREAD_M
    winner_share: float = DEFAULT_WINNER_SHARE

    @property
    def disagree_probability(self) -> float:
        """P(more of the right-place votes disagree with the winner than agree)."""
        return majority_disagrees(self.votes)

    @property
    def votes_disagree(self) -> bool:
        """More likely than not, more of the other conditions' right-place best fixes
        disagree with the winner than agree (all at the right place: a plain majority)."""
        return self.disagree_probability > 0.5

    @property
    def extrapolated(self) -> bool:
        return self.status == EXTRAPOLATED

    @property
    def disagreeing(self) -> tuple[SupportVote, ...]:
        return tuple(v for v in self.votes if not v.agrees)

    def evidence(self) -> dict[str, Any]:
        n, k = len(self.votes), len(self.disagreeing)
        if n == 0:
            why = "no other condition's traversal verified this query: nothing to compare"
        else:
            why = (
                f"{k} of {n} other conditions' best fixes disagree with the winner "
                f"({self.winner}) beyond the models' {self.level:g} region (probability "
                f"{self.disagree_probability:.2f} that most right-place ones do)"
            )
        e = self.inliers
        if e is not None and e.judged:
            why += (
                f"; {e.n_kpm} inliers: {100 * e.share:.0f} % of the {e.n_records} records of "
                f"its cell had as few (flagged below {100 * e.alpha:g} %)"
            )
        return {
            "cue": "per-traversal fixes + inliers",
            "level": float(self.level),
            "votes": [v.to_dict() for v in self.votes],
            "disagreeing": k,
            "voting_conditions": n,
            "disagree_probability": float(self.disagree_probability),
            "inliers": None if e is None else e.to_dict(),
            "widened_by": self.widened_by,
            "summary": why,
        }

    @property
    def widened_by(self) -> str | None:
        """What an extrapolated fix is widened by: "votes", "pair_offsets" (the inlier
        cue), "votes+pair_offsets" or None (a supported fix, or one flagged by the votes
        alone while they widen by nothing: ``vote_weight`` 0, answered as unflagged)."""
        if not self.extrapolated:
            return None
        parts = []
        if self.votes_disagree and self.disagreeing and self.vote_weight > 0.0:
            parts.append("votes")
        e = self.inliers
        if e is not None and e.below and self.offsets is not None and len(self.offsets[0]):
            parts.append("pair_offsets")
        return "+".join(parts) or None


def _gauss_pdf(d: FloatArray, mean: FloatArray, cov: FloatArray) -> float:
    x = np.asarray(d, float) - np.asarray(mean, float)
    c = np.asarray(cov, float)
    return float(np.exp(-0.5 * x @ np.linalg.solve(c, x)) / (2 * np.pi * np.sqrt(np.linalg.det(c))))


def right_place_probability(
    vote: TraversalFix,
    winner: TraversalFix,
    d: FloatArray,
    offsets: tuple[FloatArray, FloatArray] | None,
) -> float:
    """P(the voter's fix is at the right place | its offset ``d`` from the winner).

    Prior: its own bin's wrong-place rate ``q`` (``vote.wrong_place_prob``). At the
    right place, d = e_vote - e_winner with e_vote ~ N(0, C_vote) and the winner's error
    one of the map's between-pair offsets (``offsets``: each pair once, the same-kind
    ones near 0, so this also covers agreement). At a wrong place, d ~ N(0, wrong-place
    covariance + C_w). Bayes' rule; no parameter. A model file without the offsets
    leaves the prior, 1 - q."""
    q = float(vote.wrong_place_prob)
    if q <= 0.0 or vote.wrong_place_cov is None:
        return 1.0
    if offsets is None or not len(offsets[0]):
        return 1.0 - q
    cv, cw = np.asarray(vote.covariance, float), np.asarray(winner.covariance, float)
    means, covs = offsets
    right = float(np.mean([_gauss_pdf(d, -m, cv + c) for m, c in zip(means, covs, strict=True)]))
    wrong = _gauss_pdf(d, np.zeros(2), np.asarray(vote.wrong_place_cov, float) + cw)
    num = (1.0 - q) * right
    den = num + q * wrong
    return float(num / den) if den > 0.0 else 1.0 - q


def majority_disagrees(votes: Sequence[SupportVote]) -> float:
    """P(more of the right-place votes disagree than agree), each vote at the right
    place independently with its ``right_place`` probability (no right-place vote: no
    majority). With every vote at the right place: 1 or 0, the plain majority."""
    total = 0.0
    for valid in itertools.product((False, True), repeat=len(votes)):
        p, k_dis, k_agree = 1.0, 0, 0
        for v, ok in zip(votes, valid, strict=True):
            p *= v.right_place if ok else 1.0 - v.right_place
            if ok:
                k_dis += not v.agrees
                k_agree += v.agrees
        if k_dis > k_agree:
            total += p
    return total


def assess_support(
    winner: TraversalFix,
    others: Sequence[TraversalFix],
    level: float = DEFAULT_SUPPORT_LEVEL,
    inliers: InlierEvidence | None = None,
    offsets: tuple[FloatArray, FloatArray] | None = None,
    offset_weights: FloatArray | None = None,
    vote_weight: float = DEFAULT_VOTE_WEIGHT,
    offset_spread_m: float = DEFAULT_OFFSET_SPREAD_M,
) -> Support:
    """:class:`Support` of ``winner`` from the other traversals' best fixes and, when
    given, the inlier cue and the map's between-pair offsets in the frame of ``xy``
    (module doc)."""
    limit = -2.0 * np.log1p(-level)  # chi-square quantile, 2 dof
    best: dict[str, TraversalFix] = {}
    for f in others:
        if f.condition == winner.condition or f.traversal == winner.traversal:
            continue
        if f.condition not in best or f.n_kpm > best[f.condition].n_kpm:
            best[f.condition] = f
    votes = []
    for c in sorted(best):
        f = best[c]
        d = np.asarray(f.xy, float) - np.asarray(winner.xy, float)
        cov = np.asarray(winner.covariance, float) + np.asarray(f.covariance, float)
        m2 = float(d @ np.linalg.solve(cov, d))
        r = right_place_probability(f, winner, d, offsets)
        votes.append(SupportVote(c, f.traversal, int(f.n_kpm), d, m2, bool(m2 <= limit),
                                 np.asarray(f.covariance, float), r))  # fmt: skip
    below = inliers is not None and inliers.below and offsets is not None and len(offsets[0]) > 0
    status = EXTRAPOLATED if majority_disagrees(votes) > 0.5 or below else SUPPORTED
    return Support(status, tuple(votes), level, winner.traversal, inliers, offsets, offset_weights,
                   vote_weight, offset_spread_m)  # fmt: skip


def alternatives(support: Support) -> tuple[float, list[tuple[float, FloatArray, FloatArray]]]:
    """(winner's weight, [(weight, error mean (2,), covariance (2, 2))]) of the widening.

    The winner counts once and each vote ``vote_weight`` times its right-place chance;
    the pair-offset widening gives all but ``winner_share`` of the winner's weight to the
    map's pairs, each pair's scatter widened by ``offset_spread_m`` (a new pair's offset
    about a stored one).
    Alternatives of zero weight are left out."""
    by = (support.widened_by or "").split("+")
    w0: float = 1.0
    alts: list[tuple[float, FloatArray, FloatArray]] = []
    if "votes" in by:  # the winner and each vote count once, a vote by its right-place chance
        k = max(float(support.vote_weight), 0.0)
        dis = support.disagreeing
        n_eff = 1.0 + k * sum(v.right_place for v in support.votes)
        alts = [(k * v.right_place / n_eff, -v.offset, v.covariance) for v in dis]
        alts = [a for a in alts if a[0] > 0.0]
        w0 = 1.0 - sum(w for w, _, _ in alts)
    if "pair_offsets" in by:  # the winner's cell has no evidence: its share goes to the map's pairs
        assert support.offsets is not None
        means, covs = support.offsets
        pw = support.offset_weights
        if pw is None or len(pw) != len(means):
            pw = np.full(len(means), 1.0 / len(means))
        extra = float(support.offset_spread_m) ** 2 * np.eye(2)
        keep = min(max(float(support.winner_share), 0.0), 1.0)
        alts += [(w0 * (1.0 - keep) * float(p), m, c + extra)
                 for p, m, c in zip(pw, means, covs, strict=True) if p > 0]  # fmt: skip
        w0 *= keep
    return w0, alts


def _widened_mixture(
    core: GaussianMixture, support: Support, floor: GaussianMixture | None, fw: float = 0.0
) -> GaussianMixture:
    w0, alts = alternatives(support)
    keep = [core] if w0 > 0.0 else []  # the pair-offset widening has the winner among them
    weights = [c.weights * w0 for c in keep] + [np.array([w]) for w, _, _ in alts]
    means = [c.means for c in keep] + [m[None, :] for _, m, _ in alts]
    covs = [c.covs for c in keep] + [c[None] for _, _, c in alts]
    mix = GaussianMixture(np.concatenate(weights), np.concatenate(means), np.concatenate(covs))
    if floor is None or fw <= 0.0:
        return mix
    return GaussianMixture(
        np.concatenate([mix.weights * (1.0 - fw), [fw]]),
        np.concatenate([mix.means, floor.means]),
        np.concatenate([mix.covs, floor.covs]),
    )


def _second_moment(mix: GaussianMixture) -> FloatArray:
    outer = np.einsum("ki,kj->kij", mix.means, mix.means)
    return np.asarray(np.einsum("k,kij->ij", mix.weights, mix.covs + outer))


def _split_floor(u: Uncertainty) -> tuple[GaussianMixture, GaussianMixture | None]:
    """(mixture without the wrong-place floor, the floor alone; its weight is
    ``u.floor_weight``)."""
    mix = u.mixture
    if u.floor_weight <= 0.0:
        return mix, None
    return u.core_mixture(), GaussianMixture(np.ones(1), mix.means[-1:], mix.covs[-1:])


def _psd_max(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a + (b - a)_+`` (negative eigenvalues of b - a dropped): >= both a and b in the
    positive-semidefinite order, so no direction's variance is below either's."""
    vals, vecs = np.linalg.eigh(0.5 * ((b - a) + (b - a).T))
    return np.asarray(a + (vecs * np.maximum(vals, 0.0)) @ vecs.T)


def widen_gaussian(u: Uncertainty, support: Support, seed: int = 0) -> Uncertainty:
    """The Gaussian model's answer widened for an extrapolated fix (unchanged otherwise).

    The mixture of the winner's answer (its own bounds: P(||delta|| <= sigma_c) = c,
    interpolated) and the alternatives gives the c-quantiles of ||delta|| (Monte Carlo,
    fixed seed); the served bound is the larger of that and the unwidened bound (the
    served P(||delta|| <= r) is the smaller of the two), so a widened bound is never
    narrower than the same fix's unwidened one, and it still holds at least c of the
    mixture. The covariance (what an SPF takes as R) is the mixture's second moment
    about zero, raised where needed to the unwidened covariance (:func:`_psd_max`).
    """
    w0, alts = alternatives(support)
    if not alts or u.bounds is None:
        return u
    rng = np.random.default_rng(seed)
    radii = np.linspace(0.0, _reach(u.bounds, alts), 2048)
    own = _winner_cdf(u.levels, u.bounds, radii)
    cdf = w0 * own
    for w, m, c in alts:
        x = sample_mixture(GaussianMixture(np.ones(1), m[None], c[None]), WIDEN_SAMPLES, rng)
        r = np.sort(np.hypot(x[:, 0], x[:, 1]))
        cdf += w * np.searchsorted(r, radii, side="right") / r.size
    cdf = np.minimum(cdf, own)  # the union of the two discs
    bounds = np.maximum(np.interp(u.levels, cdf, radii), u.bounds)
    bounds = np.where(np.isfinite(u.bounds), bounds, np.inf)
    core = GaussianMixture(np.ones(1), np.zeros((1, 2)), u.covariance[None])
    mix = _widened_mixture(core, support, None)
    prob = u.prob_within
    if u.radius is not None:
        prob = float(np.interp(u.radius, radii, cdf))
        if u.prob_within is not None:
            prob = min(prob, float(u.prob_within))
    cov = _psd_max(np.asarray(u.covariance, float), _second_moment(mix))
    return replace(u, covariance=cov, mixture=mix, bounds=bounds, equivalent_radii=bounds,
                   prob_within=prob)  # fmt: skip


def _reach(bounds: FloatArray, alts: Sequence[tuple[float, FloatArray, FloatArray]]) -> float:
    fin = bounds[np.isfinite(bounds)]
    far = max(float(np.hypot(*m)) + 5.0 * float(np.sqrt(np.trace(c))) for _, m, c in alts)
    return max(float(fin.max()) * 2.0 if fin.size else 1.0, far)


def _winner_cdf(levels: FloatArray, bounds: FloatArray, radii: FloatArray) -> FloatArray:
    """P(||delta|| <= r) of the winner's answer from its (level, bound) pairs: linear
    between them, 0 at r = 0, 1 beyond the last finite bound's level (the grid's top)."""
    ok = np.isfinite(bounds)
    b, c = np.asarray(bounds)[ok], np.asarray(levels)[ok]
    order = np.argsort(b)
    b, c = np.concatenate([[0.0], b[order]]), np.concatenate([[0.0], c[order]])
    return np.asarray(np.interp(radii, b, np.maximum.accumulate(c), right=1.0))


def widen_gmm(u: Uncertainty, support: Support, seed: int = 0) -> Uncertainty:
    """The GMM's answer widened for an extrapolated fix (unchanged otherwise).

    The mixture gains the alternatives (the wrong-place floor stays last). Each level's
    region is the widened mixture's density contour {p_w >= t} at the lower of two
    thresholds: its own HDR threshold (Monte Carlo, fixed seed), and the lowest p_w over
    the unwidened region (draws of the unwidened mixture inside it). So the widened
    region contains the unwidened one (never narrower, at any level) and holds at
    least c of the widened mixture. Its area, radial bounds and covariance are never
    below the unwidened ones either."""
    _, alts = alternatives(support)
    if not alts:
        return u
    core, floor = _split_floor(u)
    mix = _widened_mixture(core, support, floor, u.floor_weight)
    points, logp = sample_with_log_density(mix, WIDEN_HDR_SAMPLES, seed)
    thresholds = np.quantile(logp, 1.0 - u.levels)
    if u.log_thresholds is not None:
        thresholds = np.minimum(thresholds, _lowest_over(u, mix, seed + 1))
        # an insufficient level stays unbounded
        thresholds = np.where(np.isfinite(u.log_thresholds), thresholds, -np.inf)
    eq = np.sqrt(hdr_areas(logp, thresholds) / np.pi)
    eq = np.maximum(eq, u.equivalent_radii)
    norm = np.hypot(points[:, 0], points[:, 1])
    radial = np.quantile(norm, u.levels)
    if u.radial_bounds is not None:
        radial = np.maximum(radial, u.radial_bounds)
    prob = u.prob_within
    if u.radius is not None:
        prob = float(np.mean(norm <= u.radius))
        if u.prob_within is not None:
            prob = min(prob, float(u.prob_within))
    core_w = without_floor_of(mix, u.floor_weight)
    cov = _psd_max(np.asarray(u.covariance, float), _second_moment(core_w))
    return replace(u, mixture=mix, covariance=cov, log_thresholds=thresholds,
                   equivalent_radii=eq, radial_bounds=radial, prob_within=prob)  # fmt: skip


def _lowest_over(u: Uncertainty, widened: GaussianMixture, seed: int) -> FloatArray:
    """(L,) the lowest log p_w over each level's unwidened region {p_u >= t_u} (draws of
    the unwidened mixture that fall inside it; -inf where the region is unbounded)."""
    assert u.log_thresholds is not None
    pts, lp_u = sample_with_log_density(u.mixture, WIDEN_HDR_SAMPLES, seed)
    lp_w = mixture_logpdf(widened, pts)
    order = np.argsort(-lp_u)  # densest first: region j is a prefix of this order
    running = np.minimum.accumulate(lp_w[order])
    inside = np.searchsorted(-lp_u[order], -np.asarray(u.log_thresholds), side="right")
    out = np.full(inside.shape, np.inf)
    has = inside > 0
    out[has] = running[inside[has] - 1]
    return np.where(np.isfinite(u.log_thresholds), out, -np.inf)


def without_floor_of(mix: GaussianMixture, floor_weight: float) -> GaussianMixture:
    if floor_weight <= 0.0:
        return mix
    w = mix.weights[:-1] / mix.weights[:-1].sum()
    return GaussianMixture(w, mix.means[:-1], mix.covs[:-1])


def inside_widened(
    err: FloatArray, u_gauss: Uncertainty | None, u_gmm: Uncertainty | None
) -> dict[str, FloatArray]:
    """Whether one error (2,) lies inside each level's widened region, per kind."""
    out: dict[str, FloatArray] = {}
    e = np.asarray(err, float).reshape(1, 2)
    if u_gauss is not None and u_gauss.bounds is not None:
        out["gaussian"] = np.hypot(e[0, 0], e[0, 1]) <= u_gauss.bounds
    if u_gmm is not None and u_gmm.log_thresholds is not None:
        out["gmm"] = mixture_logpdf(u_gmm.mixture, e)[0] >= u_gmm.log_thresholds
    return out
