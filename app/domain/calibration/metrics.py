"""Calibration of predicted regions: observed confidence, ECE, coverage, sharpness.

Input is a :class:`CoverageScores`: for N held-out errors and L confidence levels,
whether each error fell strictly inside the level-c region, exactly on its boundary
(a *tie*), the model's own probability mass strictly inside / on the boundary, and a
radius summarising the region's size. Any model can be scored this way (the error
models' adapter is ``error_model.evaluate.score_records``).

Definitions
-----------
- Observed confidence (paper eq. for p_hat_c): ``p_c = mean_i 1[inside_i or tie_i]``.
- ECE: ``mean_c |p_c - c|`` over the levels in ``ECE_LEVELS`` (0.05 ... 0.95).
- Tie-aware observed confidence (randomized PIT): a tie counts as inside with
  probability ``pi_c = clip((c - P_in) / P_on, 0, 1)``, where ``P_in`` / ``P_on`` are
  the model's mass strictly inside / on the boundary; with ``P_on = 0`` a tie is inside
  (as in the plain definition). Randomized with one uniform ``V_i`` per error (fixed
  seed), shared by all levels so regions stay nested: inside iff strict-inside, or tie
  and ``V_i < pi_c``. On step-valued data, where many errors equal the bound exactly,
  a perfect model's plain p_c overshoots c by the atom's mass; the tie-aware p_c
  equals c in expectation, so only sampling noise remains (about 3 % ECE at N = 120).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

ECE_LEVELS: tuple[float, ...] = tuple(round(0.05 * k, 10) for k in range(1, 20))
COVERAGE_LEVELS: tuple[float, ...] = (0.68, 0.95, 0.997)
SHARPNESS_LEVELS: tuple[float, ...] = (0.68, 0.95)
BoolArray = npt.NDArray[np.bool_]
_ARRAYS = ("inside", "tie", "mass_inside", "mass_on", "radius")


@dataclass(frozen=True, slots=True, eq=False)
class CoverageScores:
    """Per-error, per-level inclusion facts, arrays (N, L) over ``levels`` (L,).

    inside : strictly inside the region; tie : exactly on its boundary
    mass_inside, mass_on : the model's probability strictly inside / on the boundary
    radius : size of the region (bound radius, or sqrt(area / pi)); inf if unbounded
    """

    levels: FloatArray
    inside: BoolArray
    tie: BoolArray
    mass_inside: FloatArray
    mass_on: FloatArray
    radius: FloatArray

    def __post_init__(self) -> None:
        lv = np.asarray(self.levels, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "levels", lv)
        shape = np.shape(self.inside)
        for name in _ARRAYS:
            arr = np.asarray(getattr(self, name))
            if arr.ndim != 2 or arr.shape[1] != lv.size or arr.shape != shape:
                raise ValueError(f"{name} must be (N, {lv.size}) like inside, got {arr.shape}")
            object.__setattr__(self, name, arr)

    @property
    def n(self) -> int:
        return int(self.inside.shape[0])

    @classmethod
    def from_inside(
        cls, levels: Sequence[float], inside: BoolArray, radius: FloatArray | None = None
    ) -> CoverageScores:
        """Scores without tie information (every boundary case already decided)."""
        ins = np.asarray(inside, dtype=bool)
        zeros = np.zeros(ins.shape)
        rad = np.full(ins.shape, np.nan) if radius is None else np.asarray(radius, dtype=float)
        return cls(
            np.asarray(levels, dtype=float), ins, np.zeros(ins.shape, bool), zeros, zeros, rad
        )

    def subset(self, mask: npt.ArrayLike) -> CoverageScores:
        """Rows selected by a boolean mask or indices."""
        m = np.asarray(mask)
        return CoverageScores(
            self.levels,
            self.inside[m],
            self.tie[m],
            self.mass_inside[m],
            self.mass_on[m],
            self.radius[m],
        )

    @classmethod
    def concat(cls, parts: Sequence[CoverageScores]) -> CoverageScores:
        if not parts:
            raise ValueError("nothing to concatenate")
        lv = parts[0].levels
        if any(not np.array_equal(p.levels, lv) for p in parts):
            raise ValueError("scores to concatenate must share their levels")
        cat = {n: np.concatenate([getattr(p, n) for p in parts]) for n in _ARRAYS}
        return cls(lv, **cat)


def inclusion(scores: CoverageScores, *, tie_aware: bool = False, seed: int = 0) -> BoolArray:
    """Whether each error counts as inside each level's region: bool (N, L).

    Plain: inside or tie. Tie-aware: randomized tie-breaking (module docstring).
    """
    if not tie_aware:
        return np.asarray(scores.inside | scores.tie)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = (scores.levels[None, :] - scores.mass_inside) / scores.mass_on
    pi = np.where(scores.mass_on > 0, np.clip(frac, 0.0, 1.0), 1.0)
    v = np.random.default_rng(seed).uniform(size=(scores.n, 1))
    return np.asarray(scores.inside | (scores.tie & (v < pi)))


def _level_mask(scores: CoverageScores, levels: Sequence[float] | None) -> BoolArray:
    wanted = ECE_LEVELS if levels is None else levels
    mask = np.isclose(scores.levels[:, None], np.asarray(wanted)[None, :], atol=1e-9).any(axis=1)
    if not mask.any():
        raise ValueError(
            f"none of the levels {list(wanted)} was scored (have {scores.levels.tolist()})"
        )
    return mask


def observed_confidence(
    scores: CoverageScores, *, tie_aware: bool = False, seed: int = 0
) -> FloatArray:
    """Observed p_c (L,) for every scored level (NaN when N = 0)."""
    if scores.n == 0:
        return np.full(scores.levels.shape, np.nan)
    return np.asarray(inclusion(scores, tie_aware=tie_aware, seed=seed).mean(axis=0))


def expected_calibration_error(
    scores: CoverageScores,
    *,
    levels: Sequence[float] | None = None,
    tie_aware: bool = False,
    seed: int = 0,
) -> float:
    """ECE = mean |p_c - c| over ``levels`` (default ``ECE_LEVELS``), as a fraction."""
    mask = _level_mask(scores, levels)
    p = observed_confidence(scores, tie_aware=tie_aware, seed=seed)
    return float(np.mean(np.abs(p[mask] - scores.levels[mask])))


def bootstrap_indices(
    n: int, n_boot: int, rng: np.random.Generator, block: int = 1
) -> npt.NDArray[np.intp]:
    """Resampled row indices (n_boot, n) for a bootstrap of n ordered rows.

    ``block`` 1: rows drawn independently. ``block`` b > 1: the circular block bootstrap
    (Politis and Romano): ceil(n / b) runs of b consecutive rows (wrapping at the end)
    from uniform starts, cut to n rows. Rows in time order whose errors persist (a
    traversal's fixes share an offset for many frames) are not n independent draws; an
    independent resample then reports an interval far narrower than the data support.
    """
    if n <= 0:
        return np.zeros((n_boot, 0), dtype=np.intp)
    b = int(min(max(block, 1), n))
    if b == 1:
        return rng.integers(0, n, size=(n_boot, n))
    k = -(-n // b)
    starts = rng.integers(0, n, size=(n_boot, k, 1))
    return np.asarray(((starts + np.arange(b)) % n).reshape(n_boot, k * b)[:, :n], dtype=np.intp)


def block_length(timestamps: npt.ArrayLike, seconds: float) -> int:
    """Rows per bootstrap block: ``seconds`` at the median spacing of ``timestamps``
    (at least 1)."""
    t = np.asarray(timestamps, dtype=np.float64)
    steps = np.diff(t)
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if seconds <= 0 or steps.size == 0:
        return 1
    return max(int(round(seconds / float(np.median(steps)))), 1)


def _resampled_means(
    cols: FloatArray, n_boot: int, rng: np.random.Generator, block: int
) -> FloatArray:
    """Column means (n_boot, K) of ``cols`` (N, K) over :func:`bootstrap_indices`
    resamples, drawn 100 at a time (bounded memory)."""
    means = np.empty((n_boot, cols.shape[1]))
    for start in range(0, n_boot, 100):
        idx = bootstrap_indices(cols.shape[0], min(100, n_boot - start), rng, block)
        means[start : start + idx.shape[0]] = cols[idx].mean(axis=1)
    return means


def bootstrap_mean_ci(
    values: npt.ArrayLike,
    *,
    block: int = 1,
    n_boot: int = 1000,
    ci: float = 0.95,
    seed: int = 0,
) -> tuple[FloatArray, FloatArray]:
    """Percentile interval (lo, hi) of the column means of ``values`` (N,) or (N, K),
    rows resampled by :func:`bootstrap_indices` (fixed seed); NaN when N = 0."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape[0] == 0:
        nan = np.full(v.shape[1:], np.nan)
        return nan, nan.copy()
    means = _resampled_means(v.reshape(v.shape[0], -1), n_boot, np.random.default_rng(seed), block)
    alpha = 0.5 * (1.0 - ci)
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    return lo.reshape(v.shape[1:]), hi.reshape(v.shape[1:])


def bootstrap_ece(
    scores: CoverageScores,
    *,
    levels: Sequence[float] | None = None,
    tie_aware: bool = False,
    n_boot: int = 1000,
    ci: float = 0.95,
    seed: int = 0,
    block: int = 1,
) -> tuple[float, float]:
    """Percentile bootstrap interval (lo, hi) of the ECE, resampling errors (fixed seed);
    ``block`` > 1 resamples runs of that many consecutive errors (scores in time order,
    :func:`bootstrap_indices`).

    Ties are broken once (same ``seed``) and the decided inclusions are resampled.
    """
    mask = _level_mask(scores, levels)
    inc = inclusion(scores, tie_aware=tie_aware, seed=seed)[:, mask].astype(np.float64)
    lv = scores.levels[mask]
    if scores.n == 0:
        return float("nan"), float("nan")
    p = _resampled_means(inc, n_boot, np.random.default_rng(seed), block)  # (n_boot, L)
    eces = np.abs(p - lv[None, :]).mean(axis=1)
    alpha = 0.5 * (1.0 - ci)
    lo, hi = np.quantile(eces, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def coverage_at(
    scores: CoverageScores,
    levels: Sequence[float] = COVERAGE_LEVELS,
    *,
    tie_aware: bool = False,
    seed: int = 0,
) -> dict[float, float]:
    """Observed coverage at selected levels: {c: p_c} (levels that were not scored are skipped)."""
    p = observed_confidence(scores, tie_aware=tie_aware, seed=seed)
    return {
        float(c): float(p[i])
        for c in levels
        for i in np.flatnonzero(np.isclose(scores.levels, c, atol=1e-9))[:1]
    }


def sharpness(
    scores: CoverageScores, levels: Sequence[float] = SHARPNESS_LEVELS
) -> dict[float, float]:
    """Median region radius at selected levels: {c: median radius} (smaller is sharper)."""
    out: dict[float, float] = {}
    for c in levels:
        hits = np.flatnonzero(np.isclose(scores.levels, c, atol=1e-9))
        if hits.size and scores.n:
            out[float(c)] = float(np.median(scores.radius[:, hits[0]]))
    return out


@dataclass(frozen=True, slots=True)
class CalibrationReport:
    """All calibration figures of one set of scores (fractions, not percent)."""

    n: int
    ece: float
    ece_ci: tuple[float, float]
    ece_tie_aware: float
    ece_tie_aware_ci: tuple[float, float]
    coverage: Mapping[float, float]
    sharpness: Mapping[float, float]
    levels: tuple[float, ...]
    observed: tuple[float, ...]
    observed_tie_aware: tuple[float, ...]
    bootstrap_block: int = 1  # rows per resampled run behind the intervals (1: independent)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "bootstrap_block": self.bootstrap_block,
            "ece": self.ece,
            "ece_ci": list(self.ece_ci),
            "ece_tie_aware": self.ece_tie_aware,
            "ece_tie_aware_ci": list(self.ece_tie_aware_ci),
            "coverage": {str(k): v for k, v in self.coverage.items()},
            "sharpness": {str(k): v for k, v in self.sharpness.items()},
            "levels": list(self.levels),
            "observed": list(self.observed),
            "observed_tie_aware": list(self.observed_tie_aware),
        }


def calibration_report(
    scores: CoverageScores, *, n_boot: int = 1000, seed: int = 0, block: int = 1
) -> CalibrationReport:
    """ECE (plain and tie-aware, with bootstrap intervals; ``block`` as in
    :func:`bootstrap_ece`), coverage and sharpness."""
    return CalibrationReport(
        n=scores.n,
        ece=expected_calibration_error(scores),
        ece_ci=bootstrap_ece(scores, n_boot=n_boot, seed=seed, block=block),
        ece_tie_aware=expected_calibration_error(scores, tie_aware=True, seed=seed),
        ece_tie_aware_ci=bootstrap_ece(
            scores, tie_aware=True, n_boot=n_boot, seed=seed, block=block
        ),
        coverage=coverage_at(scores),
        sharpness=sharpness(scores),
        levels=tuple(scores.levels.tolist()),
        observed=tuple(observed_confidence(scores).tolist()),
        observed_tie_aware=tuple(observed_confidence(scores, tie_aware=True, seed=seed).tolist()),
        bootstrap_block=max(int(block), 1),
    )


#: Bands a held-out traversal's observed coverage is held to: the issue's real-data band
#: at 0.95, +-10 points at 0.68. Outside them the model is not a small sampling miss away
#: from calibrated for fixes like that traversal's.
COVERAGE_BANDS: Mapping[float, tuple[float, float]] = {0.68: (0.58, 0.78), 0.95: (0.90, 0.99)}


@dataclass(frozen=True, slots=True)
class CoverageWarning:
    """One level at which observed coverage left its band.

    verdict : "overconfident" (fewer errors inside the c-region than c: the regions are
        too small, the dangerous side) or "conservative" (too many: too large)
    """

    level: float
    observed: float
    band: tuple[float, float]
    verdict: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "level": self.level,
            "observed": self.observed,
            "band": list(self.band),
            "verdict": self.verdict,
        }


def coverage_warnings(
    coverage: Mapping[Any, float],
    bands: Mapping[float, tuple[float, float]] = COVERAGE_BANDS,
) -> list[CoverageWarning]:
    """The levels of ``coverage`` ({level: observed}, keys floats or their strings, as
    in :meth:`CalibrationReport.to_dict`) whose observed coverage is outside ``bands``;
    levels without a band, or missing from ``coverage``, are not judged."""
    observed = {round(float(k), 10): float(v) for k, v in coverage.items()}
    out = []
    for level, (lo, hi) in sorted(bands.items()):
        p = observed.get(round(float(level), 10))
        if p is None or lo <= p <= hi:
            continue
        out.append(
            CoverageWarning(
                float(level), p, (lo, hi), "overconfident" if p < lo else "conservative"
            )
        )
    return out
