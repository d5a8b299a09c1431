"""Simulation helpers for the filter tests: CTRV truth drawn from the filters' own model."""

from __future__ import annotations

import numpy as np

from app.domain.filters.config import SpfConfig
from app.domain.filters.motion import ctrv_transition
from app.domain.types import FloatArray, Gaussian, GaussianMixture, Measurement


def sample_psd(rng: np.random.Generator, cov: FloatArray) -> FloatArray:
    """One draw from N(0, cov) for a PSD (possibly singular) cov."""
    vals, vecs = np.linalg.eigh(cov)
    return np.asarray(vecs @ (np.sqrt(np.maximum(vals, 0.0)) * rng.standard_normal(len(vals))))


def initial_truth(rng: np.random.Generator, config: SpfConfig) -> tuple[FloatArray, float]:
    """A true initial state drawn from the filter's prior, and the map heading it is given."""
    p = config.prior
    heading = rng.uniform(-np.pi, np.pi)
    truth = np.array(
        [
            rng.uniform(-100, 100),
            rng.uniform(-100, 100),
            heading + p.heading_std * rng.standard_normal(),
            p.speed_mean + p.speed_std * rng.standard_normal(),
            p.yaw_rate_mean + p.yaw_rate_std * rng.standard_normal(),
        ]
    )
    return truth, heading


def step_truth(
    rng: np.random.Generator, truth: FloatArray, dt: float, config: SpfConfig
) -> FloatArray:
    x = ctrv_transition(truth, dt) + sample_psd(rng, config.noise.Q(dt, float(truth[2])))
    x[2] = (x[2] + np.pi) % (2 * np.pi) - np.pi
    return x


def gaussian_fix(rng: np.random.Generator, t: float, xy: FloatArray, R: FloatArray) -> Measurement:
    return Measurement(t, xy + sample_psd(rng, R), Gaussian(np.zeros(2), R))


def mixture_fix(
    rng: np.random.Generator, t: float, xy: FloatArray, mixture: GaussianMixture
) -> Measurement:
    """A fix whose error is drawn from ``mixture``; error = its moment-matched Gaussian."""
    k = rng.choice(mixture.n_components, p=mixture.weights)
    error = mixture.means[k] + sample_psd(rng, mixture.covs[k])
    return Measurement(t, xy + error, mixture.moment_matched(), mixture, {"component": int(k)})


def random_spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> FloatArray:
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n)) / n
