"""The perfect filter's credibility band: it holds a perfect filter's pooled figure."""

from __future__ import annotations

import numpy as np
from scipy import stats

from app.evaluation.filter_fleet import inflation, perfect_band


def persistent_uniform(rng: np.random.Generator, n: int, rho: float) -> np.ndarray:
    """Uniform(0, 1) values with AR(1) persistence (Gaussian copula): a perfect filter's
    level of truth, whose errors persist from frame to frame."""
    z = np.empty(n)
    z[0] = rng.normal()
    e = rng.normal(size=n) * np.sqrt(1 - rho**2)
    for t in range(1, n):
        z[t] = rho * z[t - 1] + e[t]
    return stats.norm.cdf(z)


def test_band_holds_a_perfect_filters_pooled_credibility() -> None:
    rng = np.random.default_rng(0)
    hits, trials = 0, 100
    for _ in range(trials):
        drives = [(persistent_uniform(rng, 400, 0.97), 60) for _ in range(6)]
        lo, hi = perfect_band(drives, 0.68)
        pooled = np.mean(np.concatenate([lot for lot, _ in drives]) <= 0.68)
        hits += lo <= pooled <= hi
    # nominal 95 % (measured 0.93-0.95 over seeds); 0.85 is > 3 standard errors (0.024)
    # below
    assert hits / trials > 0.85


def test_independent_frames_have_no_inflation() -> None:
    rng = np.random.default_rng(1)
    tau = inflation(rng.uniform(size=4000) <= 0.5, block=1)
    assert tau is not None and tau < 1.3
    persistent = inflation(persistent_uniform(rng, 4000, 0.98) <= 0.5, block=100)
    assert persistent is not None and persistent > 10
    assert inflation(np.ones(50, bool), block=5) is None
