"""Typed domain objects shared by every layer.

Frozen dataclasses that check their shapes on construction; pydantic lives only at
the HTTP edge. Arrays are numpy float64 unless stated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def _as_float(a: Any, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if not np.isfinite(arr).all():  # the method: np.all's dispatch costs more than the test
        raise ValueError(f"{name} has non-finite values")
    return arr


def _check_cov(cov: FloatArray, n: int, name: str = "cov") -> None:
    if cov.shape != (n, n):
        raise ValueError(f"{name} must be ({n}, {n}), got {cov.shape}")
    # np.allclose(cov, cov.T, rtol=1e-6, atol=1e-9) written out: the same test on finite
    # values without isclose's generality, which cost ~0.5 ms per session update; an
    # exactly symmetric matrix (the usual case) needs no tolerance
    d = cov - cov.T
    if d.any() and (np.abs(d) > 1e-9 + 1e-6 * np.abs(cov.T)).any():
        raise ValueError(f"{name} must be symmetric")


@dataclass(frozen=True, slots=True)
class Gaussian:
    """Multivariate normal: mean (n,), cov (n, n) symmetric PSD."""

    mean: FloatArray
    cov: FloatArray

    def __post_init__(self) -> None:
        mean = _as_float(self.mean, "mean").reshape(-1)
        cov = _as_float(self.cov, "cov")
        _check_cov(cov, mean.shape[0])
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "cov": self.cov.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Gaussian:
        return cls(np.asarray(d["mean"]), np.asarray(d["cov"]))


@dataclass(frozen=True, slots=True)
class GaussianMixture:
    """Weighted sum of Gaussians: weights (k,) summing to 1, means (k, n), covs (k, n, n)."""

    weights: FloatArray
    means: FloatArray
    covs: FloatArray

    def __post_init__(self) -> None:
        w = _as_float(self.weights, "weights").reshape(-1)
        means = _as_float(self.means, "means")
        covs = _as_float(self.covs, "covs")
        if means.ndim != 2 or means.shape[0] != w.shape[0]:
            raise ValueError(f"means must be (k, n) with k={w.shape[0]}, got {means.shape}")
        k, n = means.shape
        if covs.shape != (k, n, n):
            raise ValueError(f"covs must be ({k}, {n}, {n}), got {covs.shape}")
        if np.any(w < 0) or not np.isclose(w.sum(), 1.0, atol=1e-6):
            raise ValueError(f"weights must be non-negative and sum to 1, got {w.sum():.6g}")
        for i in range(k):
            _check_cov(covs[i], n, f"covs[{i}]")
        # renormalise only real drift: dividing by a sum that is 1 within round-off would
        # move weights by an ulp and break exact (JSON) round trips of stored beliefs
        if abs(w.sum() - 1.0) > 1e-12:
            w = w / w.sum()
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "covs", covs)

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def components(self) -> list[tuple[float, Gaussian]]:
        return [
            (float(w), Gaussian(m, c))
            for w, m, c in zip(self.weights, self.means, self.covs, strict=True)
        ]

    def moment_matched(self) -> Gaussian:
        """The single Gaussian with the mixture's mean and covariance."""
        mean = self.weights @ self.means
        d = self.means - mean
        cov = np.einsum("k,kij->ij", self.weights, self.covs) + np.einsum(
            "k,ki,kj->ij", self.weights, d, d
        )
        return Gaussian(mean, 0.5 * (cov + cov.T))

    @classmethod
    def single(cls, g: Gaussian) -> GaussianMixture:
        return cls(np.ones(1), g.mean[None, :], g.cov[None, :, :])

    def to_dict(self) -> dict[str, Any]:
        return {
            "weights": self.weights.tolist(),
            "means": self.means.tolist(),
            "covs": self.covs.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GaussianMixture:
        return cls(np.asarray(d["weights"]), np.asarray(d["means"]), np.asarray(d["covs"]))


@dataclass(frozen=True, slots=True)
class Pose2:
    """Planar pose in the map frame: metres and radians (counter-clockwise from +x / east)."""

    x: float
    y: float
    heading: float

    @property
    def xy(self) -> FloatArray:
        return np.array([self.x, self.y], dtype=np.float64)


@dataclass(frozen=True, slots=True)
class RetrievalHit:
    """One candidate from global-descriptor search."""

    traversal: str
    index: int  # row in the traversal's image table
    image_id: str
    score: float  # inner product of L2-normalised descriptors


@dataclass(frozen=True, slots=True)
class VerifiedCandidate:
    """A candidate after keypoint matching and geometric verification."""

    traversal: str
    index: int
    image_id: str
    pose: Pose2
    n_putative: int
    n_kpm: int  # geometric inliers
    retrieval_score: float


@dataclass(frozen=True, slots=True)
class InlierMatches:
    """The winner's verified correspondences: query_xy, map_xy (k, 2) pixels in each
    image's working frame of ``query_size`` / ``map_size`` (width, height)."""

    query_xy: FloatArray
    map_xy: FloatArray
    query_size: tuple[int, int]
    map_size: tuple[int, int]

    def __post_init__(self) -> None:
        if self.query_xy.shape != self.map_xy.shape or self.query_xy.shape[-1:] != (2,):
            raise ValueError("query_xy and map_xy must both be (k, 2)")


@dataclass(frozen=True, slots=True)
class LocalizationResult:
    """The measurement: the best verified map image, or an explicit no-fix.

    ``winner`` is None exactly when ``status == "no_fix"``; ``reason`` says why.
    ``timings_ms`` maps stage name (decode, extract, retrieve, match, verify) to ms.
    """

    status: str  # "ok" | "no_fix"
    winner: VerifiedCandidate | None
    candidates: tuple[VerifiedCandidate, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)
    reason: str | None = None
    inliers: InlierMatches | None = None  # the winner's verified matches

    def __post_init__(self) -> None:
        if self.status not in ("ok", "no_fix"):
            raise ValueError(f"status must be 'ok' or 'no_fix', got {self.status!r}")
        if (self.status == "ok") != (self.winner is not None):
            raise ValueError("winner must be set exactly when status is 'ok'")


@dataclass(frozen=True, slots=True)
class Measurement:
    """A position fix with its error distribution, ready for a filter.

    The model is ``position = true_xy + error``: ``error`` (2-D, map frame, mean usually
    zero) is what an SPF uses as ``R``; ``error_mixture`` (map frame, means may be
    non-zero) is what a GSF uses. ``source`` records provenance (error-model version,
    traversal, bin, n_kpm) for the filter's update record.

    ``persistent_fraction`` rho in [0, 1) is the share of the error covariance that
    persists from fix to fix (``app.domain.error_model.persistence``). A filter updates
    with the white part (:meth:`white`) and carries ``rho * error.cov``
    (:meth:`persistent_cov`) beside its state; 0 treats every fix as independent.

    ``heading`` (map frame, optional) is the heading of the matched map image: what a
    filter starts from when it (re)initialises on this fix.

    ``wrong_place_prob`` epsilon in [0, 1) is the probability that the fix is at a wrong
    place, its error then ``N(0, wrong_place_cov)`` (map frame) instead of ``error``:
    the sigma-point filter weighs the fix by how much likelier the one than the other
    explains it (``filters/spf.py``). 0 (the default) takes ``error`` as the whole truth.

    ``error_hypotheses`` (map frame, optional): an extrapolated fix's widened Gaussian
    answer as the mixture it is (the winner's ``N(0, R)`` and the offsets to the
    disagreeing fixes, ``error_model/support.py``), whose second moment ``error`` then
    is. A sigma-point filter weighs the hypotheses by how well each explains the fix
    instead of fusing one R as wide as their spread; None: ``error`` alone.
    """

    timestamp: float
    position: FloatArray  # (2,)
    error: Gaussian
    error_mixture: GaussianMixture | None = None
    source: dict[str, Any] = field(default_factory=dict)
    persistent_fraction: float = 0.0
    heading: float | None = None
    wrong_place_prob: float = 0.0
    wrong_place_cov: FloatArray | None = None
    error_hypotheses: GaussianMixture | None = None

    def __post_init__(self) -> None:
        p = _as_float(self.position, "position").reshape(-1)
        if p.shape != (2,):
            raise ValueError(f"position must be (2,), got {p.shape}")
        if self.error.dim != 2:
            raise ValueError("measurement error must be 2-D")
        if self.error_mixture is not None and self.error_mixture.dim != 2:
            raise ValueError("measurement error mixture must be 2-D")
        if self.error_hypotheses is not None and self.error_hypotheses.dim != 2:
            raise ValueError("measurement error hypotheses must be 2-D")
        if not np.isfinite(self.timestamp):
            raise ValueError("timestamp must be finite")
        rho = float(self.persistent_fraction)
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"persistent_fraction must be in [0, 1), got {rho!r}")
        if self.heading is not None:
            if not math.isfinite(self.heading):
                raise ValueError(f"heading must be finite, got {self.heading!r}")
            object.__setattr__(self, "heading", float(self.heading))
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "persistent_fraction", rho)
        self._check_wrong_place()

    def _check_wrong_place(self) -> None:
        eps = float(self.wrong_place_prob)
        if not 0.0 <= eps < 1.0:
            raise ValueError(f"wrong_place_prob must be in [0, 1), got {eps!r}")
        object.__setattr__(self, "wrong_place_prob", eps)
        if self.wrong_place_cov is None:
            if eps > 0.0:
                raise ValueError("a wrong_place_prob > 0 needs its wrong_place_cov")
            return
        cov = _as_float(self.wrong_place_cov, "wrong_place_cov")
        if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
            raise ValueError(f"wrong_place_cov must be a finite (2, 2), got {cov.shape}")
        object.__setattr__(self, "wrong_place_cov", cov)

    def persistent_cov(self) -> FloatArray | None:
        """rho * error.cov (map frame), or None when nothing persists."""
        rho = self.persistent_fraction
        return None if rho == 0.0 else rho * self.error.cov

    def white(self) -> Measurement:
        """The fix with only its white error: covariances scaled by 1 - rho, means kept."""
        rho = self.persistent_fraction
        if rho == 0.0:
            return self
        keep = 1.0 - rho
        err = Gaussian(self.error.mean, keep * self.error.cov)
        mix, hyp = self.error_mixture, self.error_hypotheses
        if mix is not None:
            mix = GaussianMixture(mix.weights, mix.means, keep * mix.covs)
        if hyp is not None:
            hyp = GaussianMixture(hyp.weights, hyp.means, keep * hyp.covs)
        return Measurement(self.timestamp, self.position, err, mix, self.source,
                           heading=self.heading, wrong_place_prob=self.wrong_place_prob,
                           wrong_place_cov=self.wrong_place_cov,
                           error_hypotheses=hyp)  # fmt: skip


def wrap_angle(a: npt.ArrayLike) -> Any:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(theta: float) -> FloatArray:
    """2-D rotation matrix R(theta): ego -> map for a vehicle with heading theta."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=np.float64)
