"""The filters over many held-out drives: pooled credibility, d_err per condition, a band.

Per condition and over all drives, for each filter method: d_err over all scored frames
of the drives, the credibility at 0.68 / 0.95 / 0.997 pooled over them, and the band a
*perfect* filter's pooled credibility shows on drives like these. A perfect filter's
truth lies in its c-region with probability c at every frame, but not independently:
its errors persist for many frames, as the real filter's do, so one drive's
credibility varies about c by far more than c (1 - c) / n. The band takes that
persistence from the drives themselves: the variance inflation tau (a drive's variance
of the inside share over the independent-frame c (1 - c) / n) is estimated from how
much the drives' own credibilities spread, and a perfect filter's pooled credibility
over N frames then has variance c (1 - c) tau / N (:func:`perfect_band`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import stats

from app.domain.calibration.metrics import bootstrap_indices
from app.evaluation.fleet import drive_groups

LEVELS = (0.68, 0.95, 0.997)
N_BOOT = 400


def inflation(inside: npt.NDArray[np.bool_], block: int, seed: int = 0) -> float | None:
    """Variance of the mean of ``inside`` under a circular block bootstrap over its
    Bernoulli variance / n (1 for independent frames); None if it is all one value."""
    n = inside.size
    p = float(inside.mean()) if n else 0.0
    if n < 2 or p in (0.0, 1.0):
        return None
    idx = bootstrap_indices(n, N_BOOT, np.random.default_rng(seed), block)
    var = float(inside[idx].mean(axis=1).var())
    return max(var * n / (p * (1.0 - p)), 1.0)


def perfect_band(
    tracks: Sequence[tuple[npt.NDArray[np.float64], int]], level: float
) -> tuple[float, float]:
    """95 % band of a perfect filter's pooled credibility at ``level`` over drives given
    as (level-of-truth series of the scored frames, bootstrap block).

    The variance inflation tau (module doc) is estimated from the spread of the drives'
    own credibilities about the pooled one, ``sum_k n_k (p_k - p)^2 / ((K - 1) p (1 - p))``,
    with a t quantile of K - 1 degrees of freedom; with fewer than three drives, from the
    block bootstrap within each drive (:func:`inflation`), with the normal quantile.
    """
    n = np.array([lot.size for lot, _ in tracks], dtype=np.float64)
    p_k = np.array([float(np.mean(lot <= level)) if lot.size else 0.0 for lot, _ in tracks])
    total = max(float(n.sum()), 1.0)
    p = float((n * p_k).sum() / total)
    k = len(tracks)
    if k >= 3 and 0.0 < p < 1.0:
        tau = max(float((n * (p_k - p) ** 2).sum() / ((k - 1) * p * (1.0 - p))), 1.0)
        q = float(stats.t.ppf(0.975, k - 1))
    else:
        taus = [inflation(lot <= level, block) for lot, block in tracks]
        known = [t for t in taus if t is not None]
        tau = float(np.average(known, weights=[x for x, t in zip(n, taus, strict=True)
                                               if t is not None])) if known else 1.0  # fmt: skip
        q = 1.96
    half = q * float(np.sqrt(level * (1.0 - level) * tau / total))
    return max(level - half, 0.0), min(level + half, 1.0)


def filters_across_drives(
    tracks: Mapping[str, tuple[Any, Sequence[Any]]],
    conditions: Mapping[str, str],
    blocks: Mapping[str, int],
) -> dict[str, Any]:
    """``{group: {method: {"d_err_m", "credibility", "perfect_band", "drives", "frames"}}}``.

    ``tracks``: query -> (its QueryRun, its FilterRuns), as ``evaluate_filters`` keeps
    them; ``blocks``: query -> bootstrap block length (frames).
    """
    out: dict[str, Any] = {}
    for g, drives in drive_groups(conditions).items():
        drives = [q for q in drives if q in tracks]
        methods = [r.method for r in tracks[drives[0]][1]] if drives else []
        out[g] = {}
        for m in methods:
            dist, lots = [], []
            for q in drives:
                run, runs = tracks[q]
                r = next(x for x in runs if x.method == m)
                if r.started.any():
                    dist.append(r.distances(run.true_xy))
                    lots.append((r.level_of_truth[r.started], blocks[q]))
            if not dist:
                continue
            all_lot = np.concatenate([lot for lot, _ in lots])
            out[g][m] = {
                "drives": len(lots),
                "frames": int(all_lot.size),
                "d_err_m": float(np.concatenate(dist).mean()),
                "d_err_per_drive_m": [float(d.mean()) for d in dist],
                "credibility": {str(c): float(np.mean(all_lot <= c)) for c in LEVELS},
                "perfect_band": {str(c): list(perfect_band(lots, c)) for c in LEVELS},
            }
    return out


def filter_fleet_markdown(across: Mapping[str, Any]) -> str:
    """Per group: d_err and pooled credibility of each method, with the perfect band."""
    lines = ["| drives | method | d_err m | credibility 68 / 95 / 99.7 % | perfect filter's "
             "95 % band at 68 / 95 / 99.7 % |", "|---|---|---|---|---|"]  # fmt: skip
    for g, methods in across.items():
        for m, f in methods.items():
            cred = " / ".join(f"{100 * f['credibility'][str(c)]:.1f}" for c in LEVELS)
            band = " / ".join(
                f"[{100 * f['perfect_band'][str(c)][0]:.0f}, {100 * f['perfect_band'][str(c)][1]:.0f}]"
                for c in LEVELS
            )
            lines.append(f"| {g} ({f['drives']}) | {m} | {f['d_err_m']:.2f} | {cred} | {band} |")
    return "\n".join(lines) + "\n"
