"""Innovation statistics: NIS, the chi-square gate and the predictive log-likelihood."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from app.domain.types import FloatArray


@lru_cache(maxsize=64)
def chi2_threshold(level: float, dof: int) -> float:
    """chi-square(dof) quantile at ``level``; for dof = 2 it is -2 log(1 - level)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    if dof == 2:
        return -2.0 * math.log1p(-level)
    return float(chi2.ppf(level, dof))


def innovation_stats(y: FloatArray, S: FloatArray) -> tuple[FloatArray, FloatArray]:
    """NIS and log N(y; 0, S) for a batch of innovations.

    Parameters
    ----------
    y : (L, k) innovations
    S : (L, k, k) innovation covariances

    Returns
    -------
    nis : (L,) y^T S^-1 y
    log_likelihood : (L,) -0.5 (nis + log det(2 pi S))
    """
    chol = np.linalg.cholesky(S)
    u = np.linalg.solve(chol, y[..., None])[..., 0]
    nis = np.sum(u * u, axis=-1)
    log_det = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    k = y.shape[-1]
    return nis, -0.5 * (nis + log_det + k * math.log(2.0 * math.pi))


def gate(nis: float, dof: int, level: float, reject: bool) -> tuple[float, bool, bool]:
    """The chi-square test of one update: (threshold, passed, rejected)."""
    threshold = chi2_threshold(level, dof)
    passed = bool(nis <= threshold)
    return threshold, passed, bool(reject and not passed)
