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
``level`` (2 dof). The fix is ``extrapolated`` when more condition votes disagree than
agree, else ``supported``; no vote (one condition verified) is ``supported`` with that
said in the evidence. No ground truth is used.

**Widening** (:func:`widen_gaussian`, :func:`widen_gmm`). An extrapolated fix's error
is, with the evidence at hand, either the winner's model (the winner is right) or the
offset to a disagreeing condition's fix (that condition is right). Each condition vote
and the winner count once: the winner keeps weight 1 - k / (n + 1) for k disagreeing
of n votes, each disagreeing fix gets 1 / (n + 1), a component at error -d with that
fix's model covariance. No factor is tuned: the weights are vote counts and the
spread is the observed disagreement. A supported fix is returned unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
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
from app.domain.types import FloatArray, GaussianMixture

SUPPORTED, EXTRAPOLATED = "supported", "extrapolated"
SUPPORT_STATUSES = (SUPPORTED, EXTRAPOLATED)
DEFAULT_SUPPORT_LEVEL = 0.997  # the grid's top level: "beyond what the models allow"
WIDEN_SAMPLES = 4000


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


@dataclass(frozen=True, slots=True)
class SupportVote:
    """One condition's best fix against the winner: offset (2,) map frame, m2, agrees."""

    condition: str
    traversal: str
    n_kpm: int
    offset: FloatArray
    mahalanobis2: float
    agrees: bool
    covariance: FloatArray

    def to_dict(self) -> dict[str, Any]:
        return {
            "condition": self.condition,
            "traversal": self.traversal,
            "n_kpm": self.n_kpm,
            "offset_m": [float(v) for v in self.offset],
            "distance_m": float(np.hypot(*self.offset)),
            "mahalanobis2": float(self.mahalanobis2),
            "agrees": bool(self.agrees),
        }


@dataclass(frozen=True, slots=True)
class Support:
    """The verdict: status, the votes behind it and the level they were judged at."""

    status: str
    votes: tuple[SupportVote, ...]
    level: float
    winner: str = ""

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
                f"({self.winner}) beyond the models' {self.level:g} region"
            )
        return {
            "cue": "per-traversal fixes",
            "level": float(self.level),
            "votes": [v.to_dict() for v in self.votes],
            "disagreeing": k,
            "voting_conditions": n,
            "summary": why,
        }


def assess_support(
    winner: TraversalFix,
    others: Sequence[TraversalFix],
    level: float = DEFAULT_SUPPORT_LEVEL,
) -> Support:
    """:class:`Support` of ``winner`` from the other traversals' best fixes (module doc)."""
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
        votes.append(SupportVote(c, f.traversal, int(f.n_kpm), d, m2, bool(m2 <= limit),
                                 np.asarray(f.covariance, float)))  # fmt: skip
    k = sum(not v.agrees for v in votes)
    status = EXTRAPOLATED if k > len(votes) - k else SUPPORTED
    return Support(status, tuple(votes), level, winner.traversal)


def alternatives(support: Support) -> tuple[float, list[tuple[float, FloatArray, FloatArray]]]:
    """(winner's weight, [(weight, error mean (2,), covariance (2, 2))]) of the widening."""
    n, dis = len(support.votes), support.disagreeing
    if not support.extrapolated or not dis:
        return 1.0, []
    share = 1.0 / (n + 1)
    return 1.0 - share * len(dis), [(share, -v.offset, v.covariance) for v in dis]


def _widened_mixture(
    core: GaussianMixture, support: Support, floor: GaussianMixture | None, fw: float = 0.0
) -> GaussianMixture:
    w0, alts = alternatives(support)
    weights = [core.weights * w0] + [np.array([w]) for w, _, _ in alts]
    means = [core.means] + [m[None, :] for _, m, _ in alts]
    covs = [core.covs] + [c[None] for _, _, c in alts]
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


def widen_gaussian(u: Uncertainty, support: Support, seed: int = 0) -> Uncertainty:
    """The Gaussian model's answer widened for an extrapolated fix (unchanged otherwise).

    The radial bounds become the c-quantiles of ||delta|| under the mixture of the
    winner's answer (its own bounds: P(||delta|| <= sigma_c) = c, interpolated) and the
    alternatives (Monte Carlo, fixed seed); the covariance is the mixture's second
    moment about zero (what an SPF takes as R).
    """
    w0, alts = alternatives(support)
    if not alts or u.bounds is None:
        return u
    rng = np.random.default_rng(seed)
    radii = np.linspace(0.0, _reach(u.bounds, alts), 2048)
    cdf = w0 * _winner_cdf(u.levels, u.bounds, radii)
    for w, m, c in alts:
        x = sample_mixture(GaussianMixture(np.ones(1), m[None], c[None]), WIDEN_SAMPLES, rng)
        r = np.sort(np.hypot(x[:, 0], x[:, 1]))
        cdf += w * np.searchsorted(r, radii, side="right") / r.size
    bounds = np.interp(u.levels, cdf, radii)
    bounds = np.where(np.isfinite(u.bounds), bounds, np.inf)
    core = GaussianMixture(np.ones(1), np.zeros((1, 2)), u.covariance[None])
    mix = _widened_mixture(core, support, None)
    prob = u.prob_within
    if u.radius is not None:
        prob = float(np.interp(u.radius, radii, cdf))
    return replace(u, covariance=_second_moment(mix), mixture=mix, bounds=bounds,
                   equivalent_radii=bounds, prob_within=prob)  # fmt: skip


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
    """The GMM's answer widened for an extrapolated fix (unchanged otherwise): the mixture
    gains the alternatives (the wrong-place floor stays last), and the regions become
    the widened mixture's own highest-density regions (Monte Carlo, fixed seed)."""
    _, alts = alternatives(support)
    if not alts:
        return u
    core, floor = _split_floor(u)
    mix = _widened_mixture(core, support, floor, u.floor_weight)
    points, logp = sample_with_log_density(mix, 20_000, seed)
    thresholds = np.quantile(logp, 1.0 - u.levels)
    if u.log_thresholds is not None:  # an insufficient level stays unbounded
        thresholds = np.where(np.isfinite(u.log_thresholds), thresholds, -np.inf)
    eq = np.sqrt(hdr_areas(logp, thresholds) / np.pi)
    norm = np.hypot(points[:, 0], points[:, 1])
    radial = np.quantile(norm, u.levels)
    prob = u.prob_within if u.radius is None else float(np.mean(norm <= u.radius))
    core_w = without_floor_of(mix, u.floor_weight)
    return replace(u, mixture=mix, covariance=_second_moment(core_w), log_thresholds=thresholds,
                   equivalent_radii=eq, radial_bounds=radial, prob_within=prob)  # fmt: skip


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
