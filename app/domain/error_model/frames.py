"""Ego <-> map frame changes of errors, covariances and mixtures.

The ego frame of a query has x along track and y to the left; the map frame is east /
north. With ``R = rotation(theta)`` (ego -> map): ``delta_map = R delta_ego``,
``Sigma_map = R Sigma_ego R^T``. Log-densities are unchanged (det R = 1), so HDR
thresholds fitted in the ego frame hold in the map frame.
"""

from __future__ import annotations

import numpy as np

from app.domain.types import FloatArray, GaussianMixture, rotation


def map_to_ego(delta_map: FloatArray, heading: float | FloatArray) -> FloatArray:
    """Errors (m, 2) in the map frame -> ego frame, ``R(theta)^T delta``.

    ``heading`` is a scalar or one heading per row (m,).
    """
    d = np.atleast_2d(np.asarray(delta_map, dtype=np.float64))
    th = np.broadcast_to(np.asarray(heading, dtype=np.float64), d.shape[:1])
    c, s = np.cos(th), np.sin(th)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def ego_to_map(delta_ego: FloatArray, heading: float | FloatArray) -> FloatArray:
    """Errors (m, 2) in the ego frame -> map frame, ``R(theta) delta``."""
    return map_to_ego(delta_ego, -np.asarray(heading, dtype=np.float64))


def cov_to_map(cov_ego: FloatArray, heading: float) -> FloatArray:
    """(2, 2) ego-frame covariance -> map frame, ``R Sigma R^T`` (re-symmetrised)."""
    r = rotation(heading)
    out = r @ cov_ego @ r.T
    # re-symmetrise: round-off of the two products leaves ~1e-16 asymmetry
    return 0.5 * (out + out.T)


def trusted_mixture(weights: FloatArray, means: FloatArray, covs: FloatArray) -> GaussianMixture:
    """A ``GaussianMixture`` built without re-validation, for the query-time hot path.

    Only for arrays derived from an already validated mixture (a rotation keeps weights,
    symmetry and PSD-ness): its ``__post_init__`` spends ~40 us on ``np.allclose``
    symmetry checks, most of a query's budget.
    """
    mix = object.__new__(GaussianMixture)
    object.__setattr__(mix, "weights", weights)
    object.__setattr__(mix, "means", means)
    object.__setattr__(mix, "covs", covs)
    return mix


def mixture_to_map(mixture_ego: GaussianMixture, heading: float) -> GaussianMixture:
    """Mixture in the ego frame -> map frame: means ``R mu_k``, covs ``R Sigma_k R^T``."""
    r = rotation(heading)
    means = mixture_ego.means @ r.T
    covs = r @ mixture_ego.covs @ r.T
    # re-symmetrise: round-off of the two products leaves ~1e-16 asymmetry
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    return trusted_mixture(mixture_ego.weights.copy(), means, covs)
