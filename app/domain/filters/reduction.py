"""Gaussian-mixture pruning and Runnalls' reduction, as free functions.

Each function takes ``residual(a, b)`` (a - b, broadcasting over rows) and
``mean(points (k, n), weights (k,))`` callables so a heading component can wrap; the
defaults are the Euclidean ones. Reference: A. R. Runnalls, "Kullback-Leibler
approach to Gaussian mixture reduction", IEEE T-AES 43(3), 2007.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

Residual = Callable[[FloatArray, FloatArray], FloatArray]
Mean = Callable[[FloatArray, FloatArray], FloatArray]
Mixture = tuple[FloatArray, FloatArray, FloatArray]


def linear_mean(points: FloatArray, weights: FloatArray) -> FloatArray:
    """sum_k weights_k points_k: (n,) for points (k, n)."""
    return np.asarray(np.asarray(weights) @ np.asarray(points))


def moment_match(
    weights: FloatArray,
    means: FloatArray,
    covs: FloatArray,
    residual: Residual = np.subtract,
    mean: Mean = linear_mean,
) -> tuple[FloatArray, FloatArray]:
    """The single Gaussian with a mixture's mean and covariance.

    ``x = mean(means, w)``, ``P = sum_k w_k (P_k + d_k d_k^T)`` with
    ``d_k = residual(x_k, x)``; ``w`` is normalised first.

    Parameters
    ----------
    weights : (k,) non-negative
    means : (k, n)
    covs : (k, n, n)

    Returns
    -------
    x : (n,), P : (n, n) symmetric
    """
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    x = mean(means, w)
    d = residual(means, x[None, :])
    P = np.einsum("k,kij->ij", w, covs) + (w[:, None] * d).T @ d
    return x, 0.5 * (P + P.T)


def merge_pair(
    w_i: float,
    x_i: FloatArray,
    P_i: FloatArray,
    w_j: float,
    x_j: FloatArray,
    P_j: FloatArray,
    residual: Residual = np.subtract,
    mean: Mean = linear_mean,
) -> tuple[float, FloatArray, FloatArray]:
    """Merge two weighted Gaussians into one with the same first two moments.

    ``w_ij = w_i + w_j``, ``x_ij = mean([x_i, x_j], [w_i, w_j] / w_ij)``,
    ``P_ij = (w_i P_i + w_j P_j) / w_ij + w_i w_j / w_ij^2 (x_i - x_j)(x_i - x_j)^T``
    with the difference taken by ``residual``.

    Returns
    -------
    w_ij : float, x_ij : (n,), P_ij : (n, n)
    """
    w_ij = float(w_i + w_j)
    a, b = w_i / w_ij, w_j / w_ij
    x_ij = mean(np.stack([x_i, x_j]), np.array([a, b]))
    d = residual(x_i, x_j)
    P_ij = a * P_i + b * P_j + a * b * np.outer(d, d)
    return w_ij, x_ij, 0.5 * (P_ij + P_ij.T)


def runnalls_cost(
    w_i: float,
    x_i: FloatArray,
    P_i: FloatArray,
    w_j: float,
    x_j: FloatArray,
    P_j: FloatArray,
    residual: Residual = np.subtract,
) -> float:
    """Runnalls' upper bound on the KL divergence caused by merging i and j.

    ``B = 0.5 [(w_i + w_j) log det P_ij - w_i log det P_i - w_j log det P_j]``;
    ``B >= 0``, and 0 for identical components.
    """
    _, _, P_ij = merge_pair(w_i, x_i, P_i, w_j, x_j, P_j, residual=residual)
    logdet = [np.linalg.slogdet(P)[1] for P in (P_ij, P_i, P_j)]
    return float(0.5 * ((w_i + w_j) * logdet[0] - w_i * logdet[1] - w_j * logdet[2]))


def pairwise_runnalls_costs(
    weights: FloatArray, means: FloatArray, covs: FloatArray, residual: Residual = np.subtract
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray]:
    """``runnalls_cost`` of every pair i < j at once: (i, j, B), each (k (k - 1) / 2,)."""
    ii, jj = _pairs(weights.shape[0])
    w_i, w_j = weights[ii], weights[jj]
    a = (w_i / (w_i + w_j))[:, None, None]
    d = residual(means[ii], means[jj])
    P_ij = a * covs[ii] + (1.0 - a) * covs[jj] + a * (1.0 - a) * d[:, :, None] * d[:, None, :]
    logdet = np.linalg.slogdet(covs)[1]
    B = 0.5 * ((w_i + w_j) * np.linalg.slogdet(P_ij)[1] - w_i * logdet[ii] - w_j * logdet[jj])
    return ii, jj, B


@lru_cache(maxsize=32)
def _pairs(k: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    ii, jj = np.triu_indices(k, k=1)
    return ii, jj


def prune(weights: FloatArray, means: FloatArray, covs: FloatArray, threshold: float) -> Mixture:
    """Drop components with weight < ``threshold`` (never the heaviest), renormalise.

    Returns
    -------
    weights (m,), means (m, n), covs (m, n, n) with m <= k
    """
    w = np.asarray(weights, dtype=np.float64)
    keep = w >= threshold
    keep[int(np.argmax(w))] = True
    kept = w[keep]
    return kept / kept.sum(), means[keep], covs[keep]


def reduce_mixture(
    weights: FloatArray,
    means: FloatArray,
    covs: FloatArray,
    max_components: int,
    residual: Residual = np.subtract,
    mean: Mean = linear_mean,
) -> Mixture:
    """Greedy Runnalls reduction: merge the cheapest pair until ``max_components`` remain.

    Parameters
    ----------
    weights : (k,), means : (k, n), covs : (k, n, n)
    max_components : int >= 1

    Returns
    -------
    weights (m,), means (m, n), covs (m, n, n), m = min(k, max_components); the merged
    component takes the place of the lower index.
    """
    if max_components < 1:
        raise ValueError(f"max_components must be >= 1, got {max_components}")
    w = np.array(weights, dtype=np.float64)
    x = np.array(means, dtype=np.float64)
    P = np.array(covs, dtype=np.float64)
    while w.shape[0] > max_components:
        ii, jj, B = pairwise_runnalls_costs(w, x, P, residual)
        p = int(np.argmin(B))
        i, j = int(ii[p]), int(jj[p])
        w[i], x[i], P[i] = merge_pair(w[i], x[i], P[i], w[j], x[j], P[j], residual, mean)
        keep = np.arange(w.shape[0]) != j
        w, x, P = w[keep], x[keep], P[keep]
    return w, x, P
