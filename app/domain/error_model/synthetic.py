"""Synthetic cross-validation records that behave like the real ones (tests, benchmarks).

- Inliers: anisotropic (along-track wider than cross-track), shrinking as n_kpm grows,
  wider for cross-condition pairs at the same n_kpm.
- Outliers (wrong place, 10-500 m, log-uniform, mostly along the route) at a rate that
  grows as n_kpm falls and under hard conditions.
- n_kpm: log-normal, lower for cross-condition pairs; no-fix records at low n_kpm.
- :func:`step_errors`: errors on a grid of ``step`` metres with a large mass at exactly
  0, like datasets whose positions are shared per place.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from app.domain.error_model.records import ErrorRecords
from app.domain.types import FloatArray


@dataclass(frozen=True, slots=True)
class SyntheticErrorSpec:
    """Parameters of :func:`synthetic_records` (metres, keypoint counts)."""

    sigma_along: float = 1.6
    sigma_cross: float = 0.6
    sigma_ref_kpm: float = 150.0
    cross_sigma_factor: float = 2.0
    outlier_rate_max: float = 0.4
    outlier_rate_min: float = 0.01
    outlier_kpm_scale: float = 120.0
    outlier_min: float = 10.0
    outlier_max: float = 500.0
    kpm_same_median: float = 420.0
    kpm_cross_median: float = 130.0
    kpm_log_sigma: float = 0.7
    no_fix_rate_at_zero: float = 0.5
    no_fix_kpm_scale: float = 15.0
    hard_conditions: Mapping[str, float] = field(
        default_factory=lambda: {"night": 2.5, "snow": 1.6}
    )


def inlier_scale(n_kpm: FloatArray, spec: SyntheticErrorSpec) -> FloatArray:
    """Inlier sigma multiplier: 1 at ``sigma_ref_kpm``, ~1/sqrt(n) beyond."""
    return np.sqrt(spec.sigma_ref_kpm / (np.asarray(n_kpm, dtype=float) + 0.3 * spec.sigma_ref_kpm))


def outlier_rate(n_kpm: FloatArray, hardness: FloatArray, spec: SyntheticErrorSpec) -> FloatArray:
    """Wrong-place probability, falling with n_kpm, times the condition's hardness."""
    base = spec.outlier_rate_min + (spec.outlier_rate_max - spec.outlier_rate_min) * np.exp(
        -np.asarray(n_kpm, dtype=float) / spec.outlier_kpm_scale
    )
    return np.minimum(base * hardness, 0.9)


def draw_errors(
    rng: np.random.Generator,
    n_kpm: FloatArray,
    cross: npt.NDArray[np.bool_],
    hardness: FloatArray,
    spec: SyntheticErrorSpec,
) -> FloatArray:
    """Ego-frame errors (n, 2) for pairs with these n_kpm / pair kinds / hardness."""
    n = n_kpm.shape[0]
    scale = inlier_scale(n_kpm, spec) * np.where(cross, spec.cross_sigma_factor, 1.0)
    err = (
        rng.standard_normal((n, 2))
        * np.array([spec.sigma_along, spec.sigma_cross])
        * scale[:, None]
    )
    out = rng.uniform(size=n) < outlier_rate(n_kpm, hardness, spec)
    r = np.exp(rng.uniform(np.log(spec.outlier_min), np.log(spec.outlier_max), size=n))
    along = rng.uniform(size=n) < 0.8
    angle = np.where(
        along, np.where(rng.uniform(size=n) < 0.5, 0.0, np.pi), rng.uniform(0, 2 * np.pi, n)
    )
    wrong = np.stack([r * np.cos(angle), r * np.sin(angle) + along * rng.normal(0, 2.0, n)], axis=1)
    return np.where(out[:, None], wrong, err)


def synthetic_records(
    rng: np.random.Generator,
    traversals: Mapping[str, str],
    n_per_pair: int,
    spec: SyntheticErrorSpec | None = None,
) -> ErrorRecords:
    """Records for every ordered (query, database) pair of distinct traversals.

    Parameters
    ----------
    traversals : name -> condition
    n_per_pair : records per ordered pair
    """
    spec = spec or SyntheticErrorSpec()
    rows = [(q, db) for q in traversals for db in traversals if q != db]
    q_names = np.repeat([q for q, _ in rows], n_per_pair)
    db_names = np.repeat([db for _, db in rows], n_per_pair)
    q_cond = np.array([traversals[q] for q in q_names], dtype=np.str_)
    db_cond = np.array([traversals[d] for d in db_names], dtype=np.str_)
    cross = q_cond != db_cond
    median = np.where(cross, spec.kpm_cross_median, spec.kpm_same_median)
    n_kpm = np.floor(median * np.exp(spec.kpm_log_sigma * rng.standard_normal(q_names.size)))
    hard = np.maximum(_hardness(q_cond, spec), _hardness(db_cond, spec))
    err = draw_errors(rng, n_kpm, cross, hard, spec)
    no_fix = rng.uniform(size=n_kpm.size) < spec.no_fix_rate_at_zero * np.exp(
        -n_kpm / spec.no_fix_kpm_scale
    )
    err[no_fix] = np.nan
    return ErrorRecords(
        n_kpm=n_kpm.astype(np.int64),
        err_ego=err,
        db_traversal=db_names,
        query_traversal=q_names,
        db_condition=db_cond,
        query_condition=q_cond,
        status=np.where(no_fix, "no_fix", "ok"),
    )


def _hardness(conditions: npt.NDArray[np.str_], spec: SyntheticErrorSpec) -> FloatArray:
    return np.array([spec.hard_conditions.get(str(c), 1.0) for c in conditions])


def step_errors(
    rng: np.random.Generator,
    n: int,
    p_zero: float = 0.4,
    step: float = 2.5,
    p_far: float = 0.05,
    max_far_steps: int = 100,
) -> FloatArray:
    """Along-track errors on a ``step`` grid (n, 2): 0 w.p. ``p_zero``, else k steps.

    k is geometric (1, 2, ...) with mean 2, or with probability ``p_far`` uniform up to
    ``max_far_steps`` (a wrong place); the sign is random and the cross-track error 0.
    """
    k = rng.geometric(0.5, size=n)
    far = rng.uniform(size=n) < p_far
    k = np.where(far, rng.integers(3, max_far_steps + 1, size=n), k)
    k = np.where(rng.uniform(size=n) < p_zero, 0, k)
    sign = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
    return np.stack([sign * k * step, np.zeros(n)], axis=1)
