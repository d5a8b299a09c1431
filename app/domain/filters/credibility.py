"""Covariance credibility of a filter's position belief, and its credible-region areas.

For a 2-D Gaussian the region of probability c is the ellipse
``d^T Sigma^-1 d <= chi2_2.ppf(c) = -2 log(1 - c)``; the 1/2/3-sigma ellipses hold
39.3 / 86.5 / 98.9 %, not 68 / 95 / 99.7 %, so levels are always chi-square quantiles.
For a mixture it is the highest-density region (``contours``). A truth point's
*credible level* is the smallest c whose region contains it: the point is inside the
level-c region exactly when its level is <= c, so one number scores every c.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.domain.error_model.contours import DEFAULT_HDR_SAMPLES, hdr_level_of, sample_log_density
from app.domain.filters.state import Belief, GsfBelief, SpfBelief
from app.domain.types import FloatArray, Gaussian, GaussianMixture

DEFAULT_LEVELS = (0.68, 0.95, 0.997)

PositionBelief = Gaussian | GaussianMixture


def position_marginal(g: Gaussian) -> Gaussian:
    """The (x, y) marginal (2-D) of a state Gaussian."""
    return Gaussian(g.mean[:2].copy(), g.cov[:2, :2].copy())


def position_marginal_mixture(m: GaussianMixture) -> GaussianMixture:
    """The (x, y) marginal of a state mixture: same weights, 2-D components."""
    return GaussianMixture(m.weights, m.means[:, :2].copy(), m.covs[:, :2, :2].copy())


def belief_position(belief: Belief) -> PositionBelief:
    """The 2-D position distribution of an SPF (Gaussian) or GSF (mixture) belief.

    It includes the belief's persistent fix error (``bias_cov``): that is where the
    vehicle may be, not only where the filter's state says the fixes point.
    """
    if isinstance(belief, SpfBelief):
        return position_marginal(belief.summary())
    if isinstance(belief, GsfBelief):
        return position_marginal_mixture(belief.reported_mixture())
    raise TypeError(f"not a filter belief: {type(belief).__name__}")


def chi2_2_quantile(level: npt.ArrayLike) -> FloatArray:
    """chi-square(2) quantile: the squared Mahalanobis radius holding ``level``."""
    return np.asarray(-2.0 * np.log1p(-np.asarray(level, dtype=np.float64)))


def credible_level(
    position: PositionBelief,
    truth: npt.ArrayLike,
    n_samples: int = DEFAULT_HDR_SAMPLES,
    seed: int = 0,
) -> FloatArray:
    """Smallest c whose credible region contains each truth point.

    Parameters
    ----------
    position : 2-D Gaussian (ellipse, exact ``1 - exp(-d^2 / 2)``) or 2-D mixture
        (highest-density region by Monte Carlo with ``n_samples`` and ``seed``)
    truth : (2,) or (m, 2) true positions

    Returns
    -------
    (m,) levels in [0, 1]
    """
    pts = np.atleast_2d(np.asarray(truth, dtype=np.float64))
    _check_2d(position)
    if isinstance(position, Gaussian):
        d = pts - position.mean[None, :]
        maha2 = np.einsum("mi,mi->m", d, np.linalg.solve(position.cov, d.T).T)
        return np.asarray(-np.expm1(-0.5 * maha2))
    return hdr_level_of(position, pts, n_samples=n_samples, seed=seed)


def in_credible_region(
    position: PositionBelief,
    truth: npt.ArrayLike,
    levels: Sequence[float] = DEFAULT_LEVELS,
    n_samples: int = DEFAULT_HDR_SAMPLES,
    seed: int = 0,
) -> FloatArray:
    """Boolean (L,) for one truth (2,), or (m, L) for (m, 2): inside the level-c region."""
    lv = credible_level(position, truth, n_samples, seed)
    inside = lv[:, None] <= np.asarray(levels, dtype=np.float64)[None, :]
    return np.asarray(inside[0] if np.ndim(truth) == 1 else inside)


def observed_confidence(
    levels_of_truth: npt.ArrayLike, levels: Sequence[float] = DEFAULT_LEVELS
) -> FloatArray:
    """Covariance credibility (L,): fraction of truth levels <= each nominal level c."""
    lv = np.asarray(levels_of_truth, dtype=np.float64).reshape(-1)
    return np.asarray(np.mean(lv[:, None] <= np.asarray(levels)[None, :], axis=0))


def gaussian_credible_area(g: Gaussian, levels: Sequence[float] = DEFAULT_LEVELS) -> FloatArray:
    """Area (m^2) of the level-c ellipse, (L,): ``pi chi2_2.ppf(c) sqrt(det Sigma)``."""
    _check_2d(g)
    return np.asarray(math.pi * chi2_2_quantile(levels) * math.sqrt(np.linalg.det(g.cov)))


def mixture_credible_area(
    m: GaussianMixture,
    levels: Sequence[float] = DEFAULT_LEVELS,
    n_samples: int = DEFAULT_HDR_SAMPLES,
    seed: int = 0,
) -> FloatArray:
    """Monte-Carlo area (m^2) of each level-c highest-density region, (L,).

    Importance estimate with X ~ p: ``area = E[1{p(X) >= t_c} / p(X)]``; the same
    seeded draws give ``t_c``, as in ``contours.hdr_log_thresholds``.
    """
    _check_2d(m)
    logp = sample_log_density(m, n_samples, seed)  # ascending
    thresholds = np.quantile(logp, 1.0 - np.asarray(levels, dtype=np.float64))
    inv_p = np.exp(-logp)
    return np.asarray([np.sum(inv_p[logp >= t]) / logp.shape[0] for t in thresholds])


def credible_area(
    position: PositionBelief,
    levels: Sequence[float] = DEFAULT_LEVELS,
    n_samples: int = DEFAULT_HDR_SAMPLES,
    seed: int = 0,
) -> FloatArray:
    """Area (m^2) of the credible region at each level, (L,), for a Gaussian or a mixture."""
    if isinstance(position, Gaussian):
        return gaussian_credible_area(position, levels)
    return mixture_credible_area(position, levels, n_samples, seed)


def _check_2d(position: PositionBelief) -> None:
    if position.dim != 2:
        raise ValueError(
            f"expected a 2-D position belief, got {position.dim}-D (take the marginal)"
        )
