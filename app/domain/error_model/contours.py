"""Highest-density regions (HDR) of Gaussian mixtures.

The region holding probability c is ``{x : p(x) >= t_c}``; ``t_c`` is the
(1 - c)-quantile of ``log p(X)`` for ``X ~ p``, found by Monte Carlo with a fixed
seed. Membership is then one density evaluation per point. For a single Gaussian the
region is the chi-square ellipse, which the tests use as the oracle.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import overload

import numpy as np
import numpy.typing as npt

from app.domain.error_model.bounds import ecdf_masses, weighted_conformal_quantiles
from app.domain.types import FloatArray, GaussianMixture

DEFAULT_HDR_SAMPLES = 20_000


def component_logpdf(mixture: GaussianMixture, points: FloatArray) -> FloatArray:
    """log N(points; mu_k, Sigma_k) for every component: (m, k) for points (m, n)."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    n = mixture.dim
    if n == 2:  # closed form (the error models' case): a batched solve is ~5x slower
        c = mixture.covs
        det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
        dx = pts[None, :, 0] - mixture.means[:, None, 0]  # (k, m)
        dy = pts[None, :, 1] - mixture.means[:, None, 1]
        num = c[:, 1, 1, None] * dx * dx - (c[:, 0, 1] + c[:, 1, 0])[:, None] * dx * dy
        maha = (num + c[:, 0, 0, None] * dy * dy) / det[:, None]
        out2 = -0.5 * (maha + np.log(det)[:, None] + 2.0 * np.log(2.0 * np.pi))
        return np.asarray(out2.T)
    chol = np.linalg.cholesky(mixture.covs)  # (k, n, n)
    diff = pts[None, :, :] - mixture.means[:, None, :]  # (k, m, n)
    sol = np.linalg.solve(chol, np.swapaxes(diff, 1, 2))  # (k, n, m)
    maha = np.sum(sol * sol, axis=1)  # (k, m)
    log_det = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)  # (k,)
    out = -0.5 * (maha + log_det[:, None] + n * np.log(2.0 * np.pi))
    return np.asarray(out.T)


def mixture_logpdf(mixture: GaussianMixture, points: FloatArray) -> FloatArray:
    """log p(points) of the mixture: (m,) for points (m, n)."""
    with np.errstate(divide="ignore"):
        log_w = np.log(mixture.weights)
    return log_sum_exp(component_logpdf(mixture, points) + log_w[None, :], axis=1)


@overload
def log_sum_exp(a: npt.ArrayLike) -> float: ...
@overload
def log_sum_exp(a: npt.ArrayLike, axis: int) -> FloatArray: ...
def log_sum_exp(a: npt.ArrayLike, axis: int | None = None) -> float | FloatArray:
    """log(sum(exp(a))) over ``axis`` (all of ``a`` when None: a float), shifted by the
    largest term so nothing overflows; a slice of only -inf gives -inf. The one
    log-sum-exp of the domain (mixture densities here, the filters' evidences), without
    scipy's per-call overhead."""
    x = np.asarray(a, dtype=np.float64)
    top = np.max(x, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        out = np.squeeze(top, axis=axis) + np.log(np.sum(np.exp(x - top), axis=axis))
    return float(out) if axis is None else np.asarray(out)


def sample_mixture(mixture: GaussianMixture, n: int, rng: np.random.Generator) -> FloatArray:
    """n draws (n, dim) from the mixture."""
    counts = rng.multinomial(n, mixture.weights)
    chol = np.linalg.cholesky(mixture.covs)
    parts = [
        mixture.means[k] + rng.standard_normal((c, mixture.dim)) @ chol[k].T
        for k, c in enumerate(counts)
        if c > 0
    ]
    return np.concatenate(parts, axis=0)


def sample_log_density(
    mixture: GaussianMixture, n_samples: int = DEFAULT_HDR_SAMPLES, seed: int = 0
) -> FloatArray:
    """Sorted log p(X) of n_samples draws X ~ mixture (ascending)."""
    rng = np.random.default_rng(seed)
    return np.sort(mixture_logpdf(mixture, sample_mixture(mixture, n_samples, rng)))


def hdr_log_thresholds(
    mixture: GaussianMixture,
    levels: Sequence[float] | FloatArray,
    n_samples: int = DEFAULT_HDR_SAMPLES,
    seed: int = 0,
) -> FloatArray:
    """Log-density thresholds t_c with P(log p(X) >= t_c) = c, one per level.

    Parameters
    ----------
    mixture : GaussianMixture
    levels : (L,) probabilities in (0, 1)
    n_samples, seed : Monte Carlo size and seed (fixed so results are reproducible)
    """
    lv = np.asarray(levels, dtype=np.float64)
    if np.any((lv <= 0.0) | (lv >= 1.0)):
        raise ValueError("HDR levels must lie in (0, 1)")
    logp = sample_log_density(mixture, n_samples, seed)
    return np.asarray(np.quantile(logp, 1.0 - lv))


def in_hdr(mixture: GaussianMixture, points: FloatArray, log_threshold: float) -> FloatArray:
    """Boolean (m,): whether each point lies in the region {log p >= log_threshold}."""
    return np.asarray(mixture_logpdf(mixture, points) >= log_threshold)


def hdr_level_of(
    mixture: GaussianMixture,
    points: FloatArray,
    n_samples: int = DEFAULT_HDR_SAMPLES,
    seed: int = 0,
) -> FloatArray:
    """Smallest c whose HDR contains each point: P(p(X) >= p(x)), shape (m,).

    A point is inside the level-c region exactly when this value is <= c, so one call
    scores every confidence level at once (used by calibration and credibility).
    """
    logp = sample_log_density(mixture, n_samples, seed)
    lp = mixture_logpdf(mixture, points)
    below = np.searchsorted(logp, lp, side="left")  # samples with log p < log p(x)
    return np.asarray(1.0 - below / logp.shape[0])


def sample_with_log_density(
    mixture: GaussianMixture, n_samples: int = DEFAULT_HDR_SAMPLES, seed: int = 0
) -> tuple[FloatArray, FloatArray]:
    """The draws behind :func:`sample_log_density`, unsorted: points (n, dim), log p (n,).

    Same seed, same draws: ``np.sort(logp)`` equals ``sample_log_density(...)``, so
    thresholds computed from it equal :func:`hdr_log_thresholds`.
    """
    rng = np.random.default_rng(seed)
    points = sample_mixture(mixture, n_samples, rng)
    return points, mixture_logpdf(mixture, points)


def hdr_areas(sample_logp: FloatArray, log_thresholds: FloatArray) -> FloatArray:
    """Area (volume) of each region ``{log p >= t}`` from draws X ~ p, shape (L,).

    Importance estimate ``E_p[1{log p(X) >= t} / p(X)]``; an unbounded region
    (t = -inf) has infinite area. The estimate is noisiest for levels near 1, where
    the region's edge is in the sparse tail of the draws.
    """
    lp = np.asarray(sample_logp, dtype=np.float64)
    t = np.asarray(log_thresholds, dtype=np.float64)
    inv_p = np.exp(-lp)
    inside = lp[None, :] >= t[:, None]
    area = (inside * inv_p[None, :]).sum(axis=1) / lp.shape[0]
    return np.where(np.isfinite(t), area, np.inf)


def conformal_log_thresholds(
    logp: FloatArray, weights: FloatArray, levels: Sequence[float] | FloatArray
) -> tuple[FloatArray, npt.NDArray[np.bool_], FloatArray, FloatArray]:
    """HDR thresholds recalibrated on data: the region holds >= c of the (weighted) points.

    The score is -log p (small = inside); the threshold for level c is the score's
    conformal upper bound at rank ceil((n + 1) c) (weighted: at c (n_eff + 1) / n_eff
    of the weighted ECDF, n_eff the Kish size). Too few points for a level gives
    t = -inf: the whole plane.

    Parameters
    ----------
    logp : (n,) log density of the fitting points under the mixture
    weights : (n,) non-negative
    levels : (L,)

    Returns
    -------
    log_thresholds : (L,)
    sufficient : (L,) bool, False where the threshold is -inf
    mass_above : (L,) weighted fraction with log p > t (strictly inside)
    mass_at : (L,) weighted fraction with log p == t (on the contour, ties)
    """
    score = -np.asarray(logp, dtype=np.float64)
    bound, ok = weighted_conformal_quantiles(score, weights, levels)
    below, at = ecdf_masses(score, weights, bound)
    return -bound, ok, below, at
