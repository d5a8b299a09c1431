"""Conformal bounds, monotone enforcement across bins and compressed ECDFs.

Split-conformal bound (Vovk; Lei et al. 2018): with n exchangeable scores
``s_1..s_n`` and a new ``s``, the order statistic ``s_(r)`` at rank
``r = ceil((n + 1) c)`` satisfies ``P(s <= s_(r)) >= c``. If ``r > n`` no finite
order statistic does, and the bound is +inf (*insufficient*, never extrapolated).

With weighted samples (a shrunk cell, see ``fit.py``) the same rule is applied to
the weighted ECDF at level ``c (n_eff + 1) / n_eff`` with the Kish effective size
``n_eff = (sum w)^2 / sum w^2``; for equal weights it is exactly the rank rule.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

# cumulative weights are sums of floats: compare with this slack
_TOL = 1e-9

OK, BORROWED, INSUFFICIENT = 0, 1, 2


def tie_tolerance(x: FloatArray) -> FloatArray:
    """Absolute slack within which a value counts as *equal* to ``x`` (a tie); -1 for +-inf."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.isfinite(x), _TOL * np.maximum(1.0, np.abs(x)), -1.0)


def conformal_rank(n: int, level: float) -> int:
    """1-based rank ``ceil((n + 1) c)``; > n means no finite bound exists."""
    # the slack keeps e.g. 20 * 0.95 = 19.000000000000004 from ceiling to 20
    return int(math.ceil((n + 1) * level - _TOL))


def kish_effective_size(weights: FloatArray) -> float:
    """``(sum w)^2 / sum w^2``: n for equal weights, less when weights are uneven."""
    w = np.asarray(weights, dtype=np.float64)
    s2 = float(np.sum(w * w))
    return float(np.sum(w)) ** 2 / s2 if s2 > 0 else 0.0


def weighted_conformal_quantiles(
    values: FloatArray, weights: FloatArray | None, levels: Sequence[float] | FloatArray
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Conformal upper bounds of ``values`` at each level.

    Parameters
    ----------
    values : (n,) scores (e.g. error norms)
    weights : (n,) non-negative, or None for equal weights
    levels : (L,) confidences in (0, 1)

    Returns
    -------
    bounds : (L,) smallest value v with weighted F(v) >= c (n_eff + 1) / n_eff; +inf
        where that exceeds 1 (too few samples for the level)
    sufficient : (L,) bool, False where the bound is +inf
    """
    v = np.asarray(values, dtype=np.float64)
    w = np.ones_like(v) if weights is None else np.asarray(weights, dtype=np.float64)
    lv = np.asarray(levels, dtype=np.float64)
    if v.size == 0:
        return np.full(lv.shape, np.inf), np.zeros(lv.shape, dtype=bool)
    order = np.argsort(v, kind="stable")
    cum = np.cumsum(w[order]) / np.sum(w)
    n_eff = kish_effective_size(w)
    target = lv * (n_eff + 1.0) / n_eff
    sufficient = target <= 1.0 + _TOL
    k = np.minimum(np.searchsorted(cum, target - _TOL, side="left"), v.size - 1)
    return np.where(sufficient, v[order][k], np.inf), sufficient


def ecdf_masses(
    values: FloatArray, weights: FloatArray | None, points: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Weighted ``F(x-)`` and ``F(x) - F(x-)`` at each point (the atom at x).

    Returns
    -------
    below : (L,) probability strictly below each point
    at : (L,) probability exactly at each point (ties within 1e-9 relative)
    """
    v = np.asarray(values, dtype=np.float64)
    w = np.ones_like(v) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / np.sum(w)
    pts = np.asarray(points, dtype=np.float64)
    tol = tie_tolerance(pts)  # an infinite bound has no atom: everything is below it
    at_mask = np.abs(v[None, :] - pts[:, None]) <= tol[:, None]
    below_mask = (v[None, :] < pts[:, None]) & ~at_mask
    return below_mask.astype(float) @ w, at_mask.astype(float) @ w


def enforce_monotone_bounds(raw: FloatArray) -> tuple[FloatArray, npt.NDArray[np.int8]]:
    """Make bounds non-increasing in n_kpm without losing per-bin coverage.

    Bins are rows in increasing n_kpm, levels are columns; +inf marks a level a bin
    could not bound. Two rules, both only ever *raise* a bound:

    1. Cumulative max from the high-n_kpm side over the finite bounds:
       ``b_i <- max_{j >= i} b_j``. Since ``b_i`` only grows, each bin keeps its own
       finite-sample guarantee ``P(||delta|| <= b_i) >= c``. Weighted isotonic
       regression (PAV) would instead *lower* some bins towards their neighbours'
       average and break that guarantee, so it is not used.
    2. A bin without enough samples takes the bound of the nearest lower-n_kpm bin
       (status "borrowed"): valid under the monotonicity assumption that errors do not
       grow with n_kpm. With no lower bin to borrow from it stays +inf
       ("insufficient").

    Parameters
    ----------
    raw : (B, L) per-bin conformal bounds, +inf where insufficient

    Returns
    -------
    bounds : (B, L) non-increasing down each column
    status : (B, L) int8: 0 ok, 1 borrowed, 2 insufficient
    """
    raw = np.asarray(raw, dtype=np.float64)
    finite = np.isfinite(raw)
    lifted = np.where(finite, raw, -np.inf)
    cummax = np.maximum.accumulate(lifted[::-1], axis=0)[::-1]
    out = np.where(finite, cummax, np.inf)
    status = np.where(finite, OK, INSUFFICIENT).astype(np.int8)
    for i in range(1, raw.shape[0]):
        borrow = ~finite[i] & np.isfinite(out[i - 1])
        out[i, borrow] = out[i - 1, borrow]
        status[i, borrow] = BORROWED
    return out, status


def compress_ecdf(
    values: FloatArray, weights: FloatArray | None, max_knots: int = 512
) -> tuple[FloatArray, FloatArray]:
    """Weighted ECDF as knots ``(x_j, F(x_j))``, at most ``max_knots`` of them.

    Exact (every distinct value) when there are few distinct values, e.g. step-valued
    errors; otherwise the knots sit at evenly spaced probabilities, so reading
    :func:`ecdf_at` is a lower bound of the true ECDF, off by at most 1 / max_knots.
    """
    v = np.asarray(values, dtype=np.float64)
    w = np.ones_like(v) if weights is None else np.asarray(weights, dtype=np.float64)
    uniq, inv = np.unique(v, return_inverse=True)
    cum = np.cumsum(np.bincount(inv, weights=w)) / np.sum(w)
    cum[-1] = 1.0
    if uniq.size > max_knots:
        targets = np.linspace(1.0 / max_knots, 1.0, max_knots)
        pick = np.unique(np.minimum(np.searchsorted(cum, targets - _TOL), uniq.size - 1))
        uniq, cum = uniq[pick], cum[pick]
    return uniq, cum


def ecdf_at(knots: FloatArray, probs: FloatArray, x: float) -> float:
    """``F(x)`` from compressed knots: probability at the last knot <= x (0 before)."""
    j = int(np.searchsorted(knots, x, side="right")) - 1
    return float(probs[j]) if j >= 0 else 0.0
