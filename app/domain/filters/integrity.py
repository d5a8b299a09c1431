"""Innovation statistics: NIS, the chi-square gate and the predictive log-likelihood."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import chi2

from app.domain.types import FloatArray

if TYPE_CHECKING:
    from app.domain.filters.config import SpfConfig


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


def informative_fix(fix_cov: FloatArray, prior_position_cov: FloatArray, max_ratio: float) -> bool:
    """Whether a fix may count toward a restart: its error's rms radius is at most
    ``max_ratio`` times the track's predicted one (trace ratio <= max_ratio^2).

    A fix that knows its position only to +-200 m cannot say a track known to +-3 m is
    lost, however many such fixes fail the gate in a row: on the paper route that is
    what corrupted frames do, verifying at the same wrong image with a few dozen
    inliers.
    """
    return bool(np.trace(fix_cov) <= max_ratio**2 * np.trace(prior_position_cov))


@dataclass(frozen=True, slots=True)
class GateOutcome:
    """The chi-square test of one update and what the filter does about it.

    ``failed_run`` is the count of fixes in a row failing the test, this one included;
    ``restart`` says it reached ``restart_after`` (the filter starts afresh from this fix).
    """

    threshold: float
    passed: bool
    rejected: bool
    failed_run: int
    restart: bool


def gate(
    nis: float,
    dof: int,
    level: float,
    reject: bool,
    failed_run: int = 0,
    restart_after: int = 0,
    counts: bool = True,
) -> GateOutcome:
    """Test one update's NIS against chi-square(dof) at ``level``.

    ``failed_run`` is the prior's count of consecutive failures; ``counts`` False (an
    odometry reading, or a fix too vague to say the track is lost: see
    ``informative_fix``) leaves it unchanged and never restarts. A restart supersedes
    rejection: the fix that completes the run is the one the filter restarts from.
    """
    threshold = chi2_threshold(level, dof)
    passed = bool(nis <= threshold)
    if not counts:
        return GateOutcome(threshold, passed, bool(reject and not passed), failed_run, False)
    run = 0 if passed else failed_run + 1
    restart = bool(restart_after > 0 and run >= restart_after)
    return GateOutcome(threshold, passed, bool(reject and not passed and not restart),
                       0 if restart else run, restart)  # fmt: skip


def gate_update(
    nis: float,
    dof: int,
    config: SpfConfig,
    failed_run: int,
    fix_cov: FloatArray | None,
    prior_position_cov: FloatArray,
) -> GateOutcome:
    """``gate`` with a filter's settings: ``fix_cov`` is the fix's error covariance (None
    for odometry); the fix counts toward a restart only if ``informative_fix``."""
    counts = fix_cov is not None and informative_fix(
        fix_cov, prior_position_cov, config.restart_max_ratio
    )
    return gate(nis, dof, config.gate_level, config.reject_outliers, failed_run,
                config.restart_after, counts)  # fmt: skip
