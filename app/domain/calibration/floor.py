"""The perfect-model floor: what a model that knows the drive population scores on these drives.

A held-out drive's fix errors are mostly its pair offset against the traversal that
serves it (lane, both traversals' map misalignment: constant over many frames) plus
per-frame scatter. A model that knows the *population* of offsets and scatter exactly,
but not which offset this drive drew, still scores a non-zero ECE on it. That model is
the yardstick beside every ECE: what a correct method can reach on the same drives.

Here the population is the fleet's own drives (all of a condition, or all of them):
every pair (drive, matched traversal) contributes its offset (the median of its ego
errors) and every fix its residual about that offset, within a stratum (by default the
pair kind: same or cross condition, what the models condition on besides n_kpm). The
perfect model's predictive for a fix is offset + residual drawn from that population,
with the region shape of each model kind:

- ``radial``: ``||delta|| <= q_c``, q_c the c-quantile of the predictive norm (the
  Gaussian model's bounds sigma_c);
- ``hdr``: ``p(delta) >= t_c``, the highest-density region of a kernel density estimate
  of the predictive (the GMM's regions).

It is scored on simulated fleets of the same size (:func:`floor_distribution`): each
drive one of the real ones with its pairs' offsets redrawn from the population and its
own residual series kept. Scoring the perfect model on the real drives themselves would
not do: their offsets *are* the population estimate, so the pooled figure would be
in-sample (about zero), which no model fitted on the map could reach.

:func:`gaussian_population_ece` is the analytic counterpart used to check it: drives
with offsets N(0, S) and scatter N(0, W) scored against the exact predictive N(0, S + W).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from app.domain.calibration.metrics import CoverageScores
from app.domain.types import FloatArray

REGION_KINDS = ("radial", "hdr")
_GRID = 256  # bins per axis of the HDR oracle's density


@dataclass(frozen=True, slots=True, eq=False)
class DrivePopulation:
    """The fixes of many drives, each as (its pair's offset, its residual), in the ego frame.

    drive : (N,) str, the held-out drive of each fix
    stratum : (N,) str, e.g. the pair kind; the oracle draws within a stratum
    offset : (N, 2) median ego error of the fix's (drive, matched traversal) pair
    residual : (N, 2) error minus that offset
    """

    drive: npt.NDArray[np.str_]
    stratum: npt.NDArray[np.str_]
    offset: FloatArray
    residual: FloatArray

    @classmethod
    def from_errors(
        cls,
        drive: npt.ArrayLike,
        pair: npt.ArrayLike,
        stratum: npt.ArrayLike,
        err: npt.ArrayLike,
    ) -> DrivePopulation:
        """From per-fix errors (N, 2) with their drive, pair label (e.g. the matched
        traversal) and stratum. A pair's offset is the median of its errors."""
        d = np.asarray(drive, dtype=np.str_)
        p = np.char.add(np.char.add(d, "|"), np.asarray(pair, dtype=np.str_))
        e = np.asarray(err, dtype=np.float64).reshape(-1, 2)
        offset = np.empty_like(e)
        for key in np.unique(p):
            rows = p == key
            offset[rows] = np.median(e[rows], axis=0)
        return cls(d, np.asarray(stratum, dtype=np.str_), offset, e - offset)

    def predictive(
        self, exclude: str, stratum: str | None, size: int, rng: np.random.Generator
    ) -> FloatArray:
        """``size`` draws of offset + residual from the fixes of drives other than
        ``exclude`` in ``stratum`` (all strata if that one has none)."""
        rows = self.drive != exclude
        if stratum is not None and np.any(rows & (self.stratum == stratum)):
            rows &= self.stratum == stratum
        idx = np.flatnonzero(rows)
        if idx.size == 0:
            raise ValueError(f"no other drive than {exclude!r} to build an oracle from")
        o = self.offset[idx[rng.integers(idx.size, size=size)]]
        return np.asarray(o + self.residual[idx[rng.integers(idx.size, size=size)]])


def radial_scores(err: FloatArray, sample: FloatArray, levels: FloatArray) -> CoverageScores:
    """Coverage of ``err`` (n, 2) by the radial c-quantile regions of ``sample``."""
    bounds = np.quantile(np.hypot(sample[:, 0], sample[:, 1]), levels)
    e = np.hypot(err[:, 0], err[:, 1])[:, None]
    inside = e <= bounds[None, :]
    return CoverageScores.from_inside(
        levels.tolist(), inside, np.broadcast_to(bounds, inside.shape)
    )


class _GridKde:
    """Gaussian kernel density of a 2-D sample, binned on a grid and smoothed (fast to
    evaluate at millions of points). The bandwidth is Scott's factor times a robust
    scale per axis (MAD): wrong-place fixes hundreds of metres off must not set it; points
    off the grid (beyond the sample's 0.5-99.5 % range plus four bandwidths) get zero
    density, outside every region below the share the far fixes leave."""

    def __init__(self, sample: FloatArray, bins: int = _GRID) -> None:
        loc = np.median(sample, axis=0)
        mad = np.median(np.abs(sample - loc), axis=0) * 1.4826
        h = np.where(mad > 1e-9, mad, 1e-3) * float(len(sample)) ** (-1.0 / 6.0)
        lo = np.quantile(sample, 0.005, axis=0) - 4.0 * h
        hi = np.quantile(sample, 0.995, axis=0) + 4.0 * h
        self.edges = [np.linspace(lo[k], hi[k], bins + 1) for k in range(2)]
        hist, _, _ = np.histogram2d(sample[:, 0], sample[:, 1], bins=self.edges)
        step = np.array([e[1] - e[0] for e in self.edges])
        dens = ndimage.gaussian_filter(hist / len(sample), sigma=h / step, mode="constant")
        with np.errstate(divide="ignore"):
            self.log = np.log(np.maximum(dens, 0.0))

    def logpdf(self, x: FloatArray) -> FloatArray:
        ij = [np.searchsorted(self.edges[k], x[:, k], side="right") - 1 for k in range(2)]
        n = self.log.shape[0]
        ok = (ij[0] >= 0) & (ij[0] < n) & (ij[1] >= 0) & (ij[1] < n)
        out = np.full(len(x), -np.inf)
        out[ok] = self.log[ij[0][ok], ij[1][ok]]
        return out


def hdr_scores(
    err: FloatArray, sample: FloatArray, levels: FloatArray, rng: np.random.Generator
) -> CoverageScores:
    """Coverage of ``err`` by the highest-density regions of a KDE of ``sample``.

    Half the draws build the density, the other half set each level's threshold (its
    (1 - c)-quantile of log density), so the thresholds are not biased by scoring the
    density's own points. Scored for coverage only (radius NaN).
    """
    perm = rng.permutation(len(sample))
    half = len(sample) // 2
    kde, held = _GridKde(sample[perm[:half]]), sample[perm[half:]]
    t = np.quantile(kde.logpdf(held), 1.0 - np.asarray(levels))
    inside = kde.logpdf(err)[:, None] >= t[None, :]
    return CoverageScores.from_inside(np.asarray(levels).tolist(), inside)


@dataclass(frozen=True, slots=True)
class FloorDistribution:
    """The perfect model's ECE on simulated fleets like the one evaluated.

    pooled : (worlds,) pooled ECE of each simulated fleet (same drive count)
    per_drive : (worlds * drives,) ECE of each simulated drive
    coverage95 : (worlds * drives,) each simulated drive's coverage at 0.95 (NaN if
        0.95 is not a level)
    """

    pooled: FloatArray
    per_drive: FloatArray
    coverage95: FloatArray

    def summary(self, marks: Sequence[float] = (0.90, 0.80)) -> dict[str, Any]:
        q = lambda v: [float(x) for x in np.quantile(v, [0.1, 0.5, 0.9])]  # noqa: E731
        cov = self.coverage95[np.isfinite(self.coverage95)]
        return {
            "pooled_ece": dict(zip(("p10", "median", "p90"), q(self.pooled), strict=True)),
            "per_drive_ece": dict(zip(("p10", "median", "p90"), q(self.per_drive), strict=True)),
            "expected_share_below": {
                str(m): float(np.mean(cov < m)) if cov.size else float("nan") for m in marks
            },
            "worlds": int(self.pooled.size),
        }


def floor_distribution(
    population: DrivePopulation,
    pair: npt.ArrayLike,
    levels: Sequence[float],
    region: str = "radial",
    n_drives: int | None = None,
    worlds: int = 400,
    draws: int = 20_000,
    seed: int = 0,
) -> FloorDistribution:
    """The perfect model of ``population`` scored on ``worlds`` simulated fleets.

    The perfect model's predictive for a fix of stratum s is offset + residual, both
    drawn from the population's fixes of stratum s (offsets weighted by their pairs'
    fix counts, as a random fix meets them). A simulated drive is one of the
    population's drives (drawn with replacement) whose every pair ``pair`` (N,) labels
    within a drive gets an offset drawn from its stratum's pair offsets, while its own
    residual series is kept (its scatter, and its run structure, stay real). A fleet has
    ``n_drives`` drives (default: as many as the population). The median of ``pooled``
    is the floor of a pooled ECE, that of ``per_drive`` the floor of one drive's.
    """
    if region not in REGION_KINDS:
        raise ValueError(f"region must be one of {REGION_KINDS}, got {region!r}")
    lv = np.asarray(levels, dtype=np.float64)
    rng = np.random.default_rng(seed)
    keys = np.char.add(np.char.add(population.drive, "|"), np.asarray(pair, dtype=np.str_))
    pairs, first, pair_of = np.unique(keys, return_index=True, return_inverse=True)
    p_stratum = population.stratum[first]
    p_offset = population.offset[first]
    p_weight = np.bincount(pair_of, minlength=len(pairs)).astype(np.float64)
    # inside[s]: (pairs of s, fixes of s, L), the region of s for offset p + residual i
    inside: dict[str, npt.NDArray[np.bool_]] = {}
    local: dict[str, npt.NDArray[np.intp]] = {}
    for s in np.unique(population.stratum):
        fixes = np.flatnonzero(population.stratum == s)
        ps = np.flatnonzero(p_stratum == s)
        w = p_weight[ps] / p_weight[ps].sum()
        sample = p_offset[ps[rng.choice(ps.size, size=draws, p=w)]]
        sample = sample + population.residual[fixes[rng.integers(fixes.size, size=draws)]]
        shifted = (p_offset[ps][:, None, :] + population.residual[fixes][None, :, :]).reshape(-1, 2)
        part = (
            radial_scores(shifted, sample, lv)
            if region == "radial"
            else hdr_scores(shifted, sample, lv, rng)
        )
        inside[str(s)] = part.inside.reshape(ps.size, fixes.size, lv.size)
        pos = np.full(len(population.drive), -1, dtype=np.intp)
        pos[fixes] = np.arange(fixes.size)
        local[str(s)] = pos
    names = np.unique(population.drive)
    k = len(names) if n_drives is None else int(n_drives)
    hit95 = np.flatnonzero(np.isclose(lv, 0.95, atol=1e-9))
    pooled, single, cov95 = np.empty(worlds), [], []
    for w_ in range(worlds):
        sums, count = np.zeros(lv.size), 0
        for d in names[rng.integers(len(names), size=k)]:
            inc = _simulated_drive(population, d, pair_of, p_stratum, p_weight, inside, local, rng)
            sums += inc.sum(axis=0)
            count += inc.shape[0]
            p = inc.mean(axis=0)
            single.append(float(np.mean(np.abs(p - lv))))
            cov95.append(float(p[hit95[0]]) if hit95.size else float("nan"))
        pooled[w_] = float(np.mean(np.abs(sums / max(count, 1) - lv)))
    return FloorDistribution(pooled, np.array(single), np.array(cov95))


def _simulated_drive(
    population: DrivePopulation,
    drive: str,
    pair_of: npt.NDArray[np.intp],
    p_stratum: npt.NDArray[np.str_],
    p_weight: FloatArray,
    inside: Mapping[str, npt.NDArray[np.bool_]],
    local: Mapping[str, npt.NDArray[np.intp]],
    rng: np.random.Generator,
) -> npt.NDArray[np.bool_]:
    """Inclusion (n, L) of ``drive``'s fixes with every pair's offset redrawn."""
    rows = np.flatnonzero(population.drive == drive)
    out = []
    for p in np.unique(pair_of[rows]):
        s = str(p_stratum[p])
        ps = np.flatnonzero(p_stratum == s)
        new = rng.choice(ps.size, p=p_weight[ps] / p_weight[ps].sum())
        fixes = rows[pair_of[rows] == p]
        out.append(inside[s][new, local[s][fixes]])
    return np.concatenate(out)


def gaussian_population_ece(
    S: FloatArray,
    W: FloatArray,
    n_drives: int,
    fixes: int,
    levels: Sequence[float],
    rng: np.random.Generator,
    worlds: int = 400,
    region: str = "radial",
    draws: int = 200_000,
) -> FloatArray:
    """ECE (``worlds``,) of the exact predictive N(0, S + W) pooled over ``n_drives``
    drives of ``fixes`` fixes, each drive with one offset ~ N(0, S) and scatter
    ~ N(0, W): the analytic perfect-model ECE for a fleet of that size. ``radial``
    regions are the predictive norm's quantiles, ``hdr`` its ellipses
    (Mahalanobis^2 <= -2 ln(1 - c), exact for a 2-D Gaussian)."""
    if region not in REGION_KINDS:
        raise ValueError(f"region must be one of {REGION_KINDS}, got {region!r}")
    lv = np.asarray(levels, dtype=np.float64)
    Ls = np.linalg.cholesky(np.asarray(S) + 1e-12 * np.eye(2))
    Lw = np.linalg.cholesky(np.asarray(W))
    if region == "radial":
        pop = rng.normal(size=(draws, 2)) @ Ls.T + rng.normal(size=(draws, 2)) @ Lw.T
        bounds = np.quantile(np.hypot(pop[:, 0], pop[:, 1]), lv)
    else:
        bounds = np.sqrt(-2.0 * np.log1p(-lv))
        whiten = np.linalg.inv(np.linalg.cholesky(np.asarray(S) + np.asarray(W)))
    out = np.empty(worlds)
    for w in range(worlds):
        off = rng.normal(size=(n_drives, 1, 2)) @ Ls.T
        e = (off + rng.normal(size=(n_drives, fixes, 2)) @ Lw.T).reshape(-1, 2)
        if region == "hdr":
            e = e @ whiten.T
        r = np.hypot(e[:, 0], e[:, 1])[:, None]
        out[w] = np.mean(np.abs((r <= bounds[None, :]).mean(axis=0) - lv))
    return out
