"""A located-with-uncertainty answer for one image: localize, then apply the error model.

This is what ``POST /v1/localize`` and session frames call. It decodes once (colour,
because the condition classifier looks at colour statistics), localizes with the
``Localizer`` and asks the served :class:`ErrorModelSet` for the fix's uncertainty:
the Gaussian (covariance in the map frame + bounds sigma_c) and the GMM (components
in the map frame + HDR levels), from the matched traversal's model and the bin of its
n_kpm, conditioned on the query's estimated condition.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from app.domain.error_model.base import Uncertainty
from app.domain.error_model.support import (
    Support,
    TraversalFix,
    assess_support,
    inlier_evidence,
    pair_offset_weights,
    pair_offsets_of,
    widen_gaussian,
    widen_gmm,
)
from app.domain.errors import InvalidInput, ModelNotReady
from app.domain.imageio import ImageLimits, decode_image
from app.domain.types import LocalizationResult, Measurement, VerifiedCandidate, wrap_angle
from app.services.localizer import Localizer, result_to_dict
from app.services.served_models import ErrorModelSet

DEFAULT_LEVELS = (0.68, 0.95, 0.997)
HEADING_HINT_TOLERANCE = math.radians(60.0)


@dataclass(frozen=True)
class Located:
    """A localization result with its uncertainty (None for a no-fix)."""

    result: LocalizationResult
    gaussian: Uncertainty | None
    gmm: Uncertainty | None
    condition: str | None
    condition_probabilities: dict[str, float]
    error_model_version: str | None
    timings_ms: dict[str, float] = field(default_factory=dict)
    support: Support | None = None  # None for a no-fix that was never a fix
    map_version: str | None = None

    def measurement(self, timestamp: float, kind: str = "gaussian") -> Measurement | None:
        """The filter's input: mixture from the GMM; the error N(0, covariance) and the
        persistent fraction of the ``kind`` model the filter will use."""
        w = self.result.winner
        if w is None or self.gaussian is None:
            return None
        mixture = self.gmm.mixture if self.gmm is not None else None
        source = {"traversal": w.traversal, "image_id": w.image_id, "n_kpm": w.n_kpm,
                  "bin": self.gaussian.bin_index, "error_model_version": self.error_model_version}  # fmt: skip
        noise = self.gmm if kind == "gmm" and self.gmm is not None else self.gaussian
        # the error N(0, covariance) of the model whose persistent share rho is taken, so
        # the persistent part rho * covariance a filter carries is that model's (a GSF's
        # is the GMM's, as `evaluate filters` has it; the Gaussian's right-place R is
        # narrower than the mixture's modes and left a GSF's posterior overconfident)
        rho = noise.persistent_fraction
        g = self.gaussian  # the chance of a wrong place (the SPF's two-component likelihood)
        # an extrapolated fix's widened Gaussian as the hypotheses it is (an SPF weighs them)
        widened = self.support is not None and self.support.extrapolated and kind != "gmm"
        return Measurement(timestamp, w.pose.xy, noise.as_gaussian(), mixture, source,
                           persistent_fraction=rho, wrong_place_prob=g.wrong_place_prob,
                           wrong_place_cov=g.wrong_place_cov(),
                           error_hypotheses=g.mixture if widened else None)  # fmt: skip


class FixService:
    """One served version: the map version's localizer with the error models fitted on it.

    A replica swaps a whole FixService (never its parts), so a request that took one
    finishes on that map and those models, whatever is published meanwhile.
    """

    def __init__(
        self,
        localizer: Localizer,
        models: ErrorModelSet | None,
        limits: ImageLimits,
        map_version: str | None = None,
    ) -> None:
        self.localizer = localizer
        self.models = models
        self.limits = limits
        self.map_version = map_version

    def with_models(self, models: ErrorModelSet) -> FixService:
        return FixService(self.localizer, models, self.limits, self.map_version)

    def locate(
        self,
        data: bytes,
        levels: Sequence[float] = DEFAULT_LEVELS,
        radius: float | None = None,
        heading_hint: float | None = None,
        on_extrapolated: str = "widen",
    ) -> Located:
        """Localize ``data`` and answer with the uncertainty of the matched traversal's
        models; a fix the other conditions' best fixes contradict is flagged
        ``extrapolated`` and widened, or with ``on_extrapolated="no_fix"`` withheld."""
        if on_extrapolated not in ON_EXTRAPOLATED:
            raise InvalidInput(f"on_extrapolated must be one of {ON_EXTRAPOLATED}")
        models = self.models
        if models is None:
            raise ModelNotReady(
                "no error models are loaded: run `credloc build-error-models` on the map"
            )
        t0 = time.perf_counter()
        image = decode_image(data, self.limits)
        decode_ms = (time.perf_counter() - t0) * 1000.0
        result = self.localizer.localize_image(image)
        result = replace(result, timings_ms={**result.timings_ms, "decode": round(decode_ms, 3)})
        if heading_hint is not None:
            result = _apply_heading_hint(result, heading_hint, self.localizer.config.inlier_floor)
        t = time.perf_counter()
        condition, probs = models.estimate_condition(image)
        g = m = support = None
        if result.winner is not None:
            w = result.winner
            try:
                g = models.predict(
                    w.traversal, w.n_kpm, w.pose.heading, condition, "gaussian", levels, radius
                )
                if models.models[w.traversal].gmm is not None:
                    m = models.predict(
                        w.traversal, w.n_kpm, w.pose.heading, condition, "gmm", levels, radius
                    )
            except ValueError as exc:  # a level that is not on the fitted grid
                raise InvalidInput(str(exc)) from exc
            support = fix_support(result, models, condition, self.localizer.config.inlier_floor)
            if support.extrapolated:
                g = widen_gaussian(g, support)
                m = None if m is None else widen_gmm(m, support)
        timings = {**result.timings_ms, "uncertainty": round((time.perf_counter() - t) * 1000.0, 3)}
        timings["total"] = round((time.perf_counter() - t0) * 1000.0, 3)
        located = Located(
            result,
            g,
            m,
            condition,
            probs,
            models.version,
            timings,
            support=support,
            map_version=self.map_version,
        )
        if support is not None and support.extrapolated and on_extrapolated == "no_fix":
            return withheld(located)
        return located


ON_EXTRAPOLATED = ("widen", "no_fix")


def fix_support(
    result: LocalizationResult, models: ErrorModelSet, condition: str | None, floor: int
) -> Support:
    """The winner against each other traversal's best verified fix (n_kpm >= ``floor``),
    each with its model's covariance for the query's estimated condition."""
    assert result.winner is not None
    best: dict[str, VerifiedCandidate] = {}
    for c in result.candidates:
        if c.n_kpm >= floor and c.traversal in models.models:
            if c.traversal not in best or c.n_kpm > best[c.traversal].n_kpm:
                best[c.traversal] = c
    conditions = models.traversal_conditions()

    def as_fix(c: VerifiedCandidate) -> TraversalFix:
        u = models.predict(c.traversal, c.n_kpm, c.pose.heading, condition, "gaussian")
        return TraversalFix(c.traversal, conditions.get(c.traversal, ""), c.pose.xy, c.n_kpm,
                            u.covariance, u.wrong_place_prob, u.wrong_place_cov())  # fmt: skip

    w = result.winner
    others = [as_fix(c) for t, c in best.items() if t != w.traversal]
    wm = models.models[w.traversal]
    inliers = inlier_evidence(wm.data, wm.group_for(condition), w.n_kpm)
    offsets = pair_offsets_of(wm.data, w.pose.heading)  # into the map frame, like xy
    weights = pair_offset_weights(wm.data, w.n_kpm)
    return assess_support(as_fix(w), others, inliers=inliers, offsets=offsets,
                          offset_weights=weights)  # fmt: skip


def withheld(loc: Located) -> Located:
    """An extrapolated fix answered as a no-fix (``on_extrapolated="no_fix"``); the
    support says why."""
    assert loc.support is not None
    reason = "extrapolated: " + str(loc.support.evidence()["summary"])
    result = replace(loc.result, status="no_fix", winner=None, reason=reason)
    return replace(loc, result=result, gaussian=None, gmm=None)


def _apply_heading_hint(result: LocalizationResult, hint: float, floor: int) -> LocalizationResult:
    """Keep only candidates facing within 60 degrees of the hint (routes driven both ways)."""
    keep = tuple(
        c
        for c in result.candidates
        if abs(float(wrap_angle(c.pose.heading - hint))) <= HEADING_HINT_TOLERANCE
    )
    if keep and keep[0].n_kpm >= floor:
        inliers = result.inliers if keep[0] == result.winner else None  # another image's
        return replace(result, status="ok", winner=keep[0], candidates=keep, reason=None,
                       inliers=inliers)  # fmt: skip
    reason = result.reason or "no verified candidate faces within 60 degrees of the heading hint"
    return replace(result, status="no_fix", winner=None, candidates=keep, reason=reason,
                   inliers=None)  # fmt: skip


def support_dict(support: Support | None) -> dict[str, Any] | None:
    """``{"status": "supported" | "extrapolated", "evidence": {...}}``, or None (no fix)."""
    if support is None:
        return None
    return {"status": support.status, "evidence": support.evidence()}


def uncertainty_dict(u: Uncertainty | None) -> dict[str, Any] | None:
    if u is None:
        return None
    out: dict[str, Any] = {
        "bin": {"index": u.bin_index, "n_kpm_range": [u.bin_edges[0], _finite(u.bin_edges[1])]},
        "levels": {
            str(c): {
                "bound_m": None if u.bounds is None else _finite(float(u.bounds[i])),
                "equivalent_radius_m": _finite(float(u.equivalent_radii[i])),
                "status": u.status[i],
            }
            for i, c in enumerate(u.levels.tolist())
        },
        "provenance": u.provenance.as_dict(),
    }
    if u.radius is not None:
        out["p_within_radius"] = {"radius_m": u.radius, "probability": u.prob_within}
    if u.log_thresholds is not None:  # the GMM's regions, so clients draw these contours
        out["hdr_log_thresholds"] = {
            str(c): _finite(float(t))
            for c, t in zip(u.levels.tolist(), u.log_thresholds, strict=True)
        }
    return out


def inliers_dict(loc: Located) -> dict[str, Any] | None:
    """The winner's verified matches, pixels rounded to 0.1."""
    m = loc.result.inliers
    if m is None:
        return None
    return {"query_size": list(m.query_size), "map_size": list(m.map_size),
            "query_xy": np.round(m.query_xy, 1).tolist(),
            "map_xy": np.round(m.map_xy, 1).tolist()}  # fmt: skip


def located_to_dict(loc: Located, model: str = "both") -> dict[str, Any]:
    """The /v1/localize reply: the CLI's fields plus uncertainty, condition, versions.

    ``uncertainty.covariance`` / ``bounds_m`` summarise the Gaussian model, or the GMM
    when ``model == "gmm"`` (``uncertainty.model`` says which).
    """
    out = result_to_dict(loc.result)
    # a copy: the session routes add the filter stage to ``loc.timings_ms`` (for /metrics)
    # after the update is stored, and a replayed answer must equal the first one
    out["timings_ms"] = dict(loc.timings_ms)
    out["error_model_version"] = loc.error_model_version
    out["map_version"] = loc.map_version
    out["condition"] = {"estimated": loc.condition, "probabilities": loc.condition_probabilities}
    out["support"] = support_dict(loc.support)
    g, m = loc.gaussian, loc.gmm
    if g is None:
        out["uncertainty"] = None
        return out
    out["n_kpm_bin"] = {
        "index": g.bin_index,
        "n_kpm_range": [g.bin_edges[0], _finite(g.bin_edges[1])],
    }
    out["uncertainty"] = {
        "model": "gaussian",  # which model "covariance" and "bounds_m" come from
        "covariance": g.covariance.tolist(),
        "bounds_m": _bounds(g.levels, g.bounds),
        "insufficient_levels": [
            str(c) for c, s in zip(g.levels.tolist(), g.status, strict=True) if s == "insufficient"
        ],
        "gmm": None if m is None else _components(m),
        "gaussian_model": uncertainty_dict(g),
        "gmm_model": uncertainty_dict(m),
    }
    if model == "gmm":
        _use_gmm_summary(out["uncertainty"], m)
    if g.radius is not None:
        out["uncertainty"]["p_within_radius"] = {
            "radius_m": g.radius,
            "gaussian": g.prob_within,
            "gmm": None if m is None else m.prob_within,
        }
    return out


def _components(m: Uncertainty) -> list[dict[str, Any]]:
    """The mixture's components; ``wrong_place`` marks the map's wrong-place floor (the
    last one when ``floor_weight`` > 0), which ``covariance`` leaves out."""
    mix = m.mixture
    floor = mix.n_components - 1 if m.floor_weight > 0.0 else -1
    return [
        {
            "weight": float(w),
            "mean": mu.tolist(),
            "covariance": c.tolist(),
            "wrong_place": i == floor,
        }
        for i, (w, mu, c) in enumerate(zip(mix.weights, mix.means, mix.covs, strict=True))
    ]


def _bounds(levels: np.ndarray, bounds: np.ndarray | None) -> dict[str, float | None]:
    if bounds is None:
        return {str(c): None for c in levels.tolist()}
    return {str(c): _finite(float(b)) for c, b in zip(levels.tolist(), bounds, strict=True)}


def _use_gmm_summary(unc: dict[str, Any], m: Uncertainty | None) -> None:
    """Top-level ``covariance`` / ``bounds_m`` from the GMM: its second moment and the
    c-quantiles of its error norm."""
    if m is None:
        return
    unc["model"] = "gmm"
    unc["covariance"] = m.covariance.tolist()
    unc["bounds_m"] = _bounds(m.levels, m.radial_bounds)


def _finite(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)
