"""The support flag over a held-out traversal's frames, and its fixes scored as served.

At query time (``app/services/fixes.py``) the per-traversal best fixes come from one
localization that verifies each traversal's best candidate. Offline the same fixes are
the query's pair runs, one per database traversal (``crossval.pair_run``, cached): the
winner is the run with the most inliers (``crossval.winner_run``, what the held-out
records are built from) and the other runs' fixes vote
(``app/domain/error_model/support.py``). Everything is done in the winner's ego frame,
the frame of the records' errors.

:func:`served_scores` scores a held-out traversal as the service answers it: a
supported fix by its cell (``evaluate.score_records``), an extrapolated one by its
widened region (``on_extrapolated=widen``, the default).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.domain.calibration.metrics import CoverageScores
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.support import (
    DEFAULT_INLIER_ALPHA,
    DEFAULT_OFFSET_SPREAD_M,
    DEFAULT_SUPPORT_LEVEL,
    DEFAULT_VOTE_WEIGHT,
    Support,
    TraversalFix,
    assess_support,
    inlier_evidence,
    pair_offset_weights,
    pair_offsets_of,
    widen_gaussian,
    widen_gmm,
)
from app.domain.error_model.traversal import TraversalErrorModel
from app.domain.types import rotation
from app.pipeline.crossval import QueryRun


@dataclass(frozen=True)
class RunSupport:
    """Per fix of a held-out traversal (rows of ``records.only_ok()``): its support."""

    supports: tuple[Support, ...]

    @property
    def extrapolated(self) -> npt.NDArray[np.bool_]:
        return np.array([s.extrapolated for s in self.supports], dtype=bool)

    @property
    def extrapolated_fraction(self) -> float:
        flags = self.extrapolated
        return float(flags.mean()) if flags.size else 0.0


def run_support(
    models: Mapping[str, TraversalErrorModel],
    runs: Sequence[QueryRun],
    conditions: Mapping[str, str],
    query_condition: Sequence[str | None] | None = None,
    level: float = DEFAULT_SUPPORT_LEVEL,
    alpha: float | None = DEFAULT_INLIER_ALPHA,
    vote_weight: float = DEFAULT_VOTE_WEIGHT,
    offset_spread_m: float = DEFAULT_OFFSET_SPREAD_M,
) -> RunSupport:
    """Support of every fixed frame of the winner run of ``runs`` (one query traversal's
    pair runs against each database traversal); ``query_condition`` per frame as the
    service estimates it (default: the run's own); ``alpha`` None: votes only (still
    weighed by the map's between-pair offsets, which the votes' right-place chance uses);
    ``vote_weight`` / ``offset_spread_m``: the widening's parameters (``support.py``)."""
    kpm = np.stack([r.n_kpm for r in runs])
    ok = np.stack([r.ok for r in runs])
    pick = np.where(ok.any(axis=0), np.where(ok, kpm, -1).argmax(axis=0), kpm.argmax(axis=0))
    n = kpm.shape[1]
    qc = list(query_condition) if query_condition is not None else [runs[0].query_condition] * n
    out = []
    for i in np.flatnonzero(ok[pick, np.arange(n)]):
        w = runs[pick[i]]
        m_w = str(w.match_traversal[i])
        h = float(w.match_heading[i])
        to_ego = rotation(h).T
        fixes = []
        for r in runs:
            if not r.ok[i]:
                continue
            m = str(r.match_traversal[i])
            model = models[m]
            u = model.predict(int(r.n_kpm[i]), float(r.match_heading[i]) - h,
                              kind="gaussian", group=model.group_for(qc[i]))  # fmt: skip
            xy = to_ego @ (np.asarray(r.fix_xy[i]) - np.asarray(w.fix_xy[i]))
            fixes.append(TraversalFix(m, conditions.get(m, ""), xy, int(r.n_kpm[i]), u.covariance,
                                      u.wrong_place_prob, u.wrong_place_cov()))  # fmt: skip
        winner = next(f for f in fixes if f.traversal == m_w)
        wm = models[m_w]
        offsets = pair_offsets_of(wm.data)  # the ego frame, like the records
        inliers = None
        if alpha is not None:
            inliers = inlier_evidence(wm.data, wm.group_for(qc[i]), winner.n_kpm, alpha)
        out.append(assess_support(winner, [f for f in fixes if f is not winner], level,
                                  inliers, offsets,
                                  pair_offset_weights(wm.data, winner.n_kpm), vote_weight,
                                  offset_spread_m))  # fmt: skip
    return RunSupport(tuple(out))


def served_scores(
    models: Mapping[str, TraversalErrorModel],
    records: ErrorRecords,
    base: CoverageScores,
    support: RunSupport,
    kind: str,
    memo: dict[tuple[object, ...], tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]]
    | None = None,
) -> CoverageScores:
    """``base`` (``score_records`` of ``records``) with every extrapolated fix's row
    replaced by its widened region's verdict (in the ego frame, like the records).
    ``memo``: verdicts kept across calls by (kind, row, the widening parameters that fix's
    widening uses), for a sweep over those parameters on the same ``records``."""
    ok = records.only_ok()
    flags = support.extrapolated
    if not flags.any():
        return base
    parts = {f: np.array(getattr(base, f), copy=True) for f in
             ("inside", "tie", "mass_inside", "mass_on", "radius")}  # fmt: skip
    levels = base.levels
    for row in np.flatnonzero(flags):
        s = support.supports[row]
        by = (s.widened_by or "").split("+")
        pairs = "pair_offsets" in by
        key = (kind, int(row), s.vote_weight if "votes" in by else None,
               s.offset_spread_m if pairs else None, s.winner_share if pairs else None)  # fmt: skip
        if memo is not None and key in memo:
            inside, radius = memo[key]
        else:
            inside, radius = _widened_verdict(models, ok, int(row), s, kind, levels)
            if memo is not None:
                memo[key] = (inside, radius)
        parts["inside"][row] = inside
        parts["tie"][row] = False
        parts["mass_inside"][row] = levels
        parts["mass_on"][row] = 0.0
        parts["radius"][row] = radius
    return CoverageScores(levels, **parts)


def _widened_verdict(
    models: Mapping[str, TraversalErrorModel],
    ok: ErrorRecords,
    row: int,
    s: Support,
    kind: str,
    levels: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    """(inside (L,), region radius (L,)) of fix ``row``'s widened answer."""
    from app.domain.error_model.contours import mixture_logpdf

    model = models[str(ok.db_traversal[row])]
    group = model.group_for(str(ok.query_condition[row]))
    u = model.predict(int(ok.n_kpm[row]), 0.0, kind=kind, levels=levels.tolist(), group=group)
    e = ok.err_ego[row]
    if kind == "gaussian":
        w = widen_gaussian(u, s, seed=row)
        assert w.bounds is not None
        return np.hypot(*e) <= w.bounds, np.asarray(w.bounds, float)
    w = widen_gmm(u, s, seed=row)
    assert w.log_thresholds is not None
    inside = mixture_logpdf(w.mixture, e[None, :])[0] >= w.log_thresholds
    return np.asarray(inside, bool), np.asarray(w.equivalent_radii, float)
