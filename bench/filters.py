"""Micro-benchmark of the filter math: median and p95 per call, as a markdown table.

Run: ``.venv/bin/python bench/filters.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from app.domain.filters.credibility import belief_position, credible_area, credible_level
from app.domain.filters.gsf import GaussianSumFilter
from app.domain.filters.motion import state_mean, state_residual
from app.domain.filters.reduction import reduce_mixture
from app.domain.filters.spf import SigmaPointFilter
from app.domain.filters.state import GsfBelief, SpfBelief
from app.domain.types import GaussianMixture, Measurement

ERROR_MIXTURE = GaussianMixture(
    np.array([0.6, 0.3, 0.1]),
    np.array([[0.0, 0.0], [4.0, 2.0], [-6.0, 3.0]]),
    np.stack([np.diag([1.0, 2.0]), np.array([[6.0, 1.5], [1.5, 3.0]]), np.eye(2) * 12.0]),
)

# the same with the error model's wrong-place floor as a 4th component (1e-5, 200 m)
FLOORED = GaussianMixture(
    np.append(ERROR_MIXTURE.weights * (1.0 - 1e-5), 1e-5),
    np.vstack([ERROR_MIXTURE.means, np.zeros((1, 2))]),
    np.concatenate([ERROR_MIXTURE.covs, (np.eye(2) * 200.0**2)[None]]),
)


def time_us(fn: Callable[[int], object], repeats: int, warmup: int = 20) -> tuple[float, float]:
    for i in range(warmup):
        fn(i)
    samples = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        fn(i)
        samples[i] = (time.perf_counter_ns() - t0) / 1e3
    return float(np.median(samples)), float(np.percentile(samples, 95))


def fixes(n: int, rng: np.random.Generator) -> list[Measurement]:
    """A car at 10 m/s on a gentle curve, one fix per 0.5 s (built before timing)."""
    out = []
    for k in range(n):
        t = 1.0 + 0.5 * k
        xy = np.array([50.0 * np.sin(0.1 * t), 50.0 * (1.0 - np.cos(0.1 * t))])
        out.append(
            Measurement(t, xy + rng.normal(size=2), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE)
        )
    return out


def cases(n: int) -> list[tuple[str, Callable[[int], object]]]:
    """(name, fn(i)) per benchmarked operation; all inputs are built here, not timed."""
    rng = np.random.default_rng(0)
    ms = fixes(n + 100, rng)
    first = Measurement(0.5, np.zeros(2), ERROR_MIXTURE.moment_matched(), ERROR_MIXTURE)

    spf = SigmaPointFilter()
    spf_start = spf.initialize(first, 0.0)
    gsf = GaussianSumFilter()
    gsf_start = gsf.initialize(first, 0.0)
    # each call updates the same converged belief with a fresh fix: steady-state cost
    spf_b = spf_start
    gsf_b = gsf_start
    for m in ms[:20]:
        spf_b = spf.update(spf_b, m).posterior
        gsf_b = gsf.update(gsf_b, m).posterior
    # the next fix, 0.5 s on, with fresh noise per call
    nxt = ms[20]
    later = [
        Measurement(nxt.timestamp, nxt.position + rng.normal(size=2), nxt.error, nxt.error_mixture)
        for _ in range(n + 100)
    ]

    floored = [
        Measurement(m.timestamp, m.position, ERROR_MIXTURE.moment_matched(), FLOORED) for m in later
    ]

    w = rng.dirichlet(np.ones(6))
    means = gsf_b.mixture.means[rng.integers(0, 2, 6)] + rng.normal(scale=0.5, size=(6, 5))
    covs = np.stack([gsf_b.mixture.covs[0]] * 6)
    spf_json = spf_b.to_dict()
    gsf_json = gsf_b.to_dict()
    pos_g, pos_m = belief_position(spf_b), belief_position(gsf_b)
    truth = gsf_b.summary().mean[:2]

    return [
        ("SPF predict+update", lambda i: spf.update(spf_b, later[i])),
        ("GSF (2x3) predict+update", lambda i: gsf.update(gsf_b, later[i])),
        (
            "GSF (2x4, 3 + wrong-place floor) predict+update",
            lambda i: gsf.update(gsf_b, floored[i]),
        ),
        (
            "Runnalls reduce 6 -> 2 (5-D)",
            lambda i: reduce_mixture(w, means, covs, 2, state_residual, state_mean),
        ),
        (
            "JSON round trip SPF belief",
            lambda i: SpfBelief.from_dict(json.loads(json.dumps(spf_json))),
        ),
        (
            "JSON round trip GSF belief",
            lambda i: GsfBelief.from_dict(json.loads(json.dumps(gsf_json))),
        ),
        ("credible level, Gaussian", lambda i: credible_level(pos_g, truth)),
        ("credible level, mixture (HDR 20k MC)", lambda i: credible_level(pos_m, truth)),
        ("credible areas 68/95/99.7, mixture", lambda i: credible_area(pos_m)),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=2000)
    n = parser.parse_args().repeats
    print("| operation | median (µs) | p95 (µs) |")
    print("|---|---:|---:|")
    for name, fn in cases(n):
        reps = n if "HDR" not in name and "areas" not in name else max(50, n // 20)
        med, p95 = time_us(fn, reps)
        print(f"| {name} | {med:.1f} | {p95:.1f} |")


if __name__ == "__main__":
    main()
