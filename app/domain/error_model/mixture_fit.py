"""Fitting a Gaussian mixture to a cell's errors (the EM part of the GMM error model).

scikit-learn's ``GaussianMixture`` (full covariances, fixed ``random_state``,
``reg_covar`` as a covariance floor) does the EM; around it:

- weighted (shrunk) cells are resampled to unweighted points (sklearn takes no
  sample weights), systematically so the result is deterministic;
- far outliers get one zero-mean broad component of their own, and no EM component
  may hold fewer than ``min_per_component`` points (otherwise maximum likelihood
  puts floor-width spikes on one or two isolated wrong-place errors);
- mixture weights are made to sum to exactly 1 so a JSON round trip is bit-exact.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture as SkGaussianMixture

from app.domain.error_model.base import CellSample
from app.domain.error_model.gaussian import (
    floor_eigenvalues,
    mahalanobis_sq,
    second_moment,
    trimmed_shape,
)
from app.domain.error_model.wrong_place import (  # noqa: F401  (re-exported)
    WrongPlaceFloor,
    wrong_place_floors,
)
from app.domain.types import FloatArray, GaussianMixture


@dataclass(frozen=True, slots=True)
class GmmConfig:
    """GMM fitting and HDR settings (see module docstring)."""

    n_components: int = 3
    select: str = "fixed"  # "fixed" | "bic"
    reg_covar: float = 0.25
    min_per_component: int = 10
    random_state: int = 0
    n_init: int = 1
    max_iter: int = 200
    max_fit_points: int = 4000
    tail_component: bool = True
    tail_level: float = 0.999
    wrong_place_floor: bool = True  # every cell can explain a wrong place (fit_gmm_cell)
    hdr_samples: int = 20_000
    hdr_seed: int = 0
    norm_knots: int = 257

    def __post_init__(self) -> None:
        if self.select not in ("fixed", "bic"):
            raise ValueError(f"select must be 'fixed' or 'bic', got {self.select!r}")
        if self.n_components < 1 or self.reg_covar <= 0.0 or self.min_per_component < 1:
            raise ValueError("need n_components >= 1, reg_covar > 0, min_per_component >= 1")

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GmmConfig:
        return cls(**{"wrong_place_floor": False, **d})  # files from before had none


def fit_points(cell: CellSample, max_points: int, seed: int) -> FloatArray:
    """Unweighted points for the EM fit (sklearn takes no sample weights).

    An equally weighted cell is used as is (subsampled past ``max_points``); a shrunk
    cell is turned into ``round(n_eff)`` points by systematic resampling of its
    weights, which is deterministic for a seed and has the lowest resampling noise.
    """
    w = cell.weights
    n = w.shape[0]
    if np.ptp(w) <= 1e-12 * w.max() and n <= max_points:
        return cell.delta
    m = int(min(max_points, max(round(cell.n_effective), 1)))
    u = np.random.default_rng(seed).uniform()
    idx = np.searchsorted(np.cumsum(w), (u + np.arange(m)) / m, side="left")
    return cell.delta[np.minimum(idx, n - 1)]


def _fit_one(points: FloatArray, k: int, config: GmmConfig) -> tuple[SkGaussianMixture, bool]:
    gm = SkGaussianMixture(
        n_components=k,
        covariance_type="full",
        reg_covar=config.reg_covar,
        random_state=config.random_state,
        n_init=config.n_init,
        max_iter=config.max_iter,
        # k-means++ seeding alone: as good a start here, without Lloyd's thread-pool cost
        init_params="k-means++",
    )
    with warnings.catch_warnings():
        # recorded in `converged` instead; sklearn also warns on tied k-means starts
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(points)
    return gm, bool(gm.converged_)


def split_tail(points: FloatArray, level: float, floor: float) -> npt.NDArray[np.bool_]:
    """Mask (n,) of far outliers: beyond the chi-square(2) ``level`` of a robust core.

    The core's shape is the trimmed second moment of the inner 75 % (C-steps), scaled
    so the median squared distance is ln 4, the chi-square(2) median (consistent for a
    Gaussian core whatever the trimming did to the scale).
    """
    w = np.full(points.shape[0], 1.0 / points.shape[0])
    d2 = mahalanobis_sq(points, trimmed_shape(points, w, 0.75, floor))
    med = float(np.median(d2))
    if med > 0.0:
        d2 = d2 * (np.log(4.0) / med)
    return np.asarray(d2 > -2.0 * np.log1p(-level))


def tail_component(tail: FloatArray, floor: float, min_support: int) -> FloatArray:
    """Covariance (2, 2) of the zero-mean broad component of the far outliers.

    Their second moment about zero; with fewer than ``min_support`` outliers the
    direction cannot be trusted, so the same total spread is made isotropic.
    """
    m2 = second_moment(tail, np.full(tail.shape[0], 1.0 / tail.shape[0]))
    if tail.shape[0] < min_support:
        m2 = 0.5 * np.trace(m2) * np.eye(2)
    return floor_eigenvalues(m2, floor)


def fit_mixture(points: FloatArray, config: GmmConfig) -> tuple[GaussianMixture, bool, float]:
    """GMM of points (n, 2): (mixture sorted by weight, converged, BIC of the core fit).

    With ``tail_component`` the far outliers (:func:`split_tail`) get one zero-mean
    broad component of their own and EM fits the rest with up to K - 1 components:
    maximum likelihood otherwise spends components on spikes at one or two isolated
    wrong-place errors. The core's K is capped by ``n // min_per_component`` and the
    number of distinct points, and chosen by BIC with ``select="bic"``.
    """
    if points.shape[0] < 2:  # a shrunk cell resampled to one point: EM needs two
        one = GaussianMixture(np.ones(1), points[:1].copy(), config.reg_covar * np.eye(2)[None])
        return one, True, 0.0
    tail = np.zeros(points.shape[0], dtype=bool)
    if config.tail_component and config.n_components > 1 and points.shape[0] > 2:
        tail = split_tail(points, config.tail_level, config.reg_covar)
    core = points[~tail]
    k_cap = config.n_components - int(tail.any())
    n_distinct = np.unique(core, axis=0).shape[0]
    k_max = max(1, min(k_cap, core.shape[0] // config.min_per_component, n_distinct))
    best: tuple[float, SkGaussianMixture, bool] | None = None
    for k in range(1, k_max + 1) if config.select == "bic" else [k_max]:
        gm, converged = _fit_supported(core, k, config)
        bic = float(gm.bic(core)) if core.shape[0] > 1 else 0.0
        if best is None or bic < best[0]:
            best = (bic, gm, converged)
    assert best is not None
    bic, gm, converged = best
    f = tail.mean()
    weights, means, covs = gm.weights_ * (1.0 - f), gm.means_, gm.covariances_
    if tail.any():
        weights = np.append(weights, f)
        means = np.vstack([means, np.zeros((1, 2))])
        covs = np.concatenate(
            [covs, tail_component(points[tail], config.reg_covar, config.min_per_component)[None]]
        )
    order = np.argsort(-weights, kind="stable")
    covs = covs[order]
    mixture = GaussianMixture(
        fixed_point_weights(weights[order]), means[order], 0.5 * (covs + np.swapaxes(covs, 1, 2))
    )
    return mixture, converged, bic


def _fit_supported(points: FloatArray, k: int, config: GmmConfig) -> tuple[SkGaussianMixture, bool]:
    """Fit with k components, dropping to k - 1 while a component has too little support.

    A component holding fewer than ``min_per_component`` points (typically one or two
    far outliers) sits at the covariance floor: a dense spike far from the data that
    the HDR would wrongly rank above the inliers' tails, and a spurious GSF hypothesis.
    """
    while True:
        gm, converged = _fit_one(points, k, config)
        if k == 1 or np.min(gm.weights_) * points.shape[0] >= config.min_per_component:
            return gm, converged
        k -= 1


def fixed_point_weights(weights: FloatArray) -> FloatArray:
    """Weights summing to exactly 1.0, so ``GaussianMixture``'s renormalisation (and thus a
    JSON round trip) leaves them bit-identical."""
    w = np.asarray(weights, dtype=np.float64) / np.sum(weights)
    for _ in range(8):
        s = float(np.sum(w))
        if s == 1.0:
            break
        w[np.argmax(w)] += 1.0 - s
    return w


def mixture_second_moment(mixture: GaussianMixture) -> FloatArray:
    """``E[delta delta^T] = sum_k w_k (Sigma_k + mu_k mu_k^T)`` (2, 2): a zero-mean R."""
    m = mixture.means
    out = np.einsum("k,kij->ij", mixture.weights, mixture.covs) + np.einsum(
        "k,ki,kj->ij", mixture.weights, m, m
    )
    return np.asarray(0.5 * (out + out.T))


# ---------------------------------------------------------------- the wrong-place floor


def with_floor(
    mixture: GaussianMixture, floor: WrongPlaceFloor, n_effective: float, strength: float
) -> tuple[GaussianMixture, float]:
    """``mixture`` with the floor as its last component, weight
    ``strength * rate / (n_effective + strength)`` (the cell's zero far errors among
    n_effective shrink the map's rate); ``(mixture, 0.0)`` unchanged when the weight is 0."""
    w = strength * floor.rate / (max(n_effective, 0.0) + strength) if strength > 0 else 0.0
    if w <= 0.0:
        return mixture, 0.0
    weights = fixed_point_weights(np.append(mixture.weights * (1.0 - w), w))
    means = np.vstack([mixture.means, np.zeros((1, 2))])
    covs = np.concatenate([mixture.covs, floor.cov[None]])
    return GaussianMixture(weights, means, covs), float(weights[-1])
