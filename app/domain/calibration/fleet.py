"""Calibration over many held-out drives: pooled figures, the per-drive spread, a drive bootstrap.

One held-out drive is one draw of its offset against the map (docs/error_models.md,
"How low can one held-out traversal's ECE go"), so its ECE mostly says which offset it
drew. Over a fleet the questions are different:

- **pooled**: all held-out fixes of the drives in one reliability diagram (does the
  95 % region hold 95 % of the fleet's fixes?);
- **per drive**: the distribution of each drive's ECE and coverage (median, 10-90 %,
  worst), and the share of drives whose coverage at 0.95 falls below 0.90 / 0.80, with a
  binomial interval (Clopper-Pearson);
- **drive bootstrap**: an interval for the pooled figure that resamples *drives* with
  replacement (their fixes travel together), not fixes: fixes of one drive share its
  offset, so resampling them says nothing about the next drive.

Inputs are :class:`~app.domain.calibration.metrics.CoverageScores`, one per drive.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import stats

from app.domain.calibration.metrics import (
    COVERAGE_LEVELS,
    CoverageScores,
    _level_mask,
    coverage_at,
    expected_calibration_error,
    inclusion,
    observed_confidence,
    sharpness,
)
from app.domain.types import FloatArray

#: coverage at 0.95 below which a drive counts as badly covered (the issue's two marks)
LOW_COVERAGE_MARKS: tuple[float, ...] = (0.90, 0.80)


@dataclass(frozen=True, slots=True)
class Spread:
    """Median, 10th / 90th percentile and worst of a per-drive figure."""

    median: float
    p10: float
    p90: float
    worst: float

    def to_dict(self) -> dict[str, float]:
        return {"median": self.median, "p10": self.p10, "p90": self.p90, "worst": self.worst}


def spread(values: npt.ArrayLike, worst: str = "max") -> Spread:
    """:class:`Spread` of ``values``; ``worst`` "max" (ECE) or "min" (coverage)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        nan = float("nan")
        return Spread(nan, nan, nan, nan)
    p10, med, p90 = np.quantile(v, [0.1, 0.5, 0.9])
    return Spread(float(med), float(p10), float(p90), float(v.max() if worst == "max" else v.min()))


def binomial_interval(k: int, n: int, ci: float = 0.90) -> tuple[float, float]:
    """Clopper-Pearson interval of a share k / n (exact, conservative)."""
    if n <= 0:
        return float("nan"), float("nan")
    a = 0.5 * (1.0 - ci)
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


def share_below(values: npt.ArrayLike, mark: float, ci: float = 0.90) -> dict[str, Any]:
    """Share of ``values`` strictly below ``mark`` with its binomial ``ci`` interval."""
    v = np.asarray(values, dtype=np.float64)
    k, n = int(np.sum(v < mark)), int(v.size)
    lo, hi = binomial_interval(k, n, ci)
    return {"mark": mark, "count": k, "n": n, "share": k / n if n else float("nan"),
            "interval": [lo, hi], "ci": ci}  # fmt: skip


def pooled_scores(drives: Sequence[CoverageScores]) -> CoverageScores:
    """All drives' scores as one set (the pooled reliability diagram's input)."""
    return CoverageScores.concat(list(drives))


def drive_bootstrap(
    drives: Sequence[CoverageScores],
    *,
    levels: Sequence[float] | None = None,
    coverage_levels: Sequence[float] = COVERAGE_LEVELS,
    n_boot: int = 2000,
    ci: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Intervals of the pooled ECE and coverage that resample whole drives.

    Each resample draws len(drives) drives with replacement and pools their fixes (a
    drive with more fixes weighs more, as in the pooled figure itself). The ECE's
    interval is the percentile one. Coverage is a ratio of per-drive sums whose drive
    values are strongly skewed (a drive with a large offset has a low coverage), where
    percentile intervals over a dozen drives run well short of their level; its
    interval is the bootstrap-t (studentized with the ratio's linearised standard
    error), which holds it much better (tests).
    """
    if not drives:
        raise ValueError("no drives to resample")
    lv = drives[0].levels
    mask = _level_mask(drives[0], levels)
    sums = np.stack([inclusion(d).sum(axis=0) for d in drives]).astype(np.float64)  # (D, L)
    counts = np.array([d.n for d in drives], dtype=np.float64)
    idx = np.random.default_rng(seed).integers(0, len(drives), size=(n_boot, len(drives)))
    n = counts[idx].sum(axis=1)
    keep = n > 0
    idx, n = idx[keep], n[keep]
    p = sums[idx].sum(axis=1) / n[:, None]  # (B, L)
    eces = np.abs(p[:, mask] - lv[mask][None, :]).mean(axis=1)
    a = 0.5 * (1.0 - ci)
    out: dict[str, Any] = {"n_boot": n_boot, "ci": ci, "drives": len(drives),
                           "ece": np.quantile(eces, [a, 1 - a]).tolist()}  # fmt: skip
    p_hat = sums.sum(axis=0) / counts.sum()
    se_hat = _ratio_se(sums, counts, p_hat)
    cov = {}
    for c in coverage_levels:
        hit = np.flatnonzero(np.isclose(lv, c, atol=1e-9))
        if not hit.size:
            continue
        j = int(hit[0])
        se_b = _ratio_se(sums[idx, j], counts[idx], p[:, j])
        t = (p[:, j] - p_hat[j]) / np.where(se_b > 0, se_b, np.inf)
        t_lo, t_hi = np.quantile(t, [a, 1 - a])
        lo, hi = p_hat[j] - t_hi * se_hat[j], p_hat[j] - t_lo * se_hat[j]
        cov[str(c)] = [float(max(lo, 0.0)), float(min(hi, 1.0))]
    out["coverage"] = cov
    return out


def _ratio_se(sums: FloatArray, counts: FloatArray, p: FloatArray) -> FloatArray:
    """Linearised standard error of sum(sums) / sum(counts) over drives (axis -2 for
    (.., D, L) sums, -1 for (.., D)): cluster-robust, drives as clusters."""
    if sums.ndim == 2 and counts.ndim == 1:  # (D, L), (D,)
        d = sums - counts[:, None] * p[None, :]
        k = sums.shape[0]
        return np.asarray(np.sqrt(k / max(k - 1, 1) * (d**2).sum(axis=0)) / counts.sum())
    d = sums - counts * p[:, None]  # (B, D)
    k = sums.shape[1]
    return np.asarray(np.sqrt(k / max(k - 1, 1) * (d**2).sum(axis=1)) / counts.sum(axis=1))


def drive_figures(scores: CoverageScores) -> dict[str, Any]:
    """One drive's ECE, coverage (0.68 / 0.95 / 0.997) and median 95 % bound."""
    return {
        "n": scores.n,
        "ece": expected_calibration_error(scores) if scores.n else float("nan"),
        "coverage": {str(k): v for k, v in coverage_at(scores).items()},
        "sharpness_m": {str(k): v for k, v in sharpness(scores).items()},
    }


def fleet_figures(
    drives: Mapping[str, CoverageScores],
    floor: Mapping[str, CoverageScores] | None = None,
    *,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """Pooled and per-drive calibration of ``drives`` (name -> scores), with the floor.

    ``floor`` holds the same drives scored by a perfect model of their population
    (:mod:`app.domain.calibration.floor`); its pooled ECE, per-drive spread and shares
    of badly covered drives are reported beside ours (``floor_*`` keys).
    """
    names = [k for k, s in drives.items() if s.n > 0]
    if not names:
        raise ValueError("no drive has a fix to score")
    pooled = pooled_scores([drives[k] for k in names])
    per = {k: drive_figures(drives[k]) for k in names}
    out: dict[str, Any] = {
        "drives": len(names),
        "fixes": pooled.n,
        "ece": expected_calibration_error(pooled),
        "ece_tie_aware": expected_calibration_error(pooled, tie_aware=True),
        "coverage": {str(k): v for k, v in coverage_at(pooled).items()},
        "sharpness_m": {str(k): v for k, v in sharpness(pooled).items()},
        "drive_bootstrap": drive_bootstrap([drives[k] for k in names], n_boot=n_boot, seed=seed),
        "per_drive": _per_drive(per),
        "drive_names": names,
        "curve": {
            "levels": pooled.levels.tolist(),
            "observed": observed_confidence(pooled).tolist(),
        },
    }
    if floor is not None:
        fl = {k: floor[k] for k in names if k in floor and floor[k].n > 0}
        if fl:
            fpooled = pooled_scores(list(fl.values()))
            out["floor_ece"] = expected_calibration_error(fpooled)
            out["floor_coverage"] = {str(k): v for k, v in coverage_at(fpooled).items()}
            out["floor_per_drive"] = _per_drive({k: drive_figures(s) for k, s in fl.items()})
    return out


def _per_drive(per: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    eces = [f["ece"] for f in per.values()]
    cov95 = [f["coverage"].get("0.95", np.nan) for f in per.values()]
    return {
        "ece": spread(eces).to_dict(),
        "coverage_0.95": spread(cov95, worst="min").to_dict(),
        "below": {str(m): share_below(cov95, m) for m in LOW_COVERAGE_MARKS},
        "drives": {k: {"ece": f["ece"], "coverage": f["coverage"]} for k, f in per.items()},
    }
