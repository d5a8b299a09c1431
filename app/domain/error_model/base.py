"""The sensor error model contract: what a fitted model answers at query time.

A sensor error model maps the cue of a fix (``n_kpm``, the verified keypoint inliers of
the winning match) and, optionally, a *group* covariate (e.g. same- vs cross-condition
pair) to the distribution of the position error ``delta = predicted - true``. Models
are fitted in the ego frame of the query (``delta_ego = R(theta)^T delta_map``) and
answer in the map frame for the heading ``theta`` of the matched image.

Every variant (:class:`~app.domain.error_model.gaussian.GaussianErrorModel`,
:class:`~app.domain.error_model.gmm.GmmErrorModel`) implements :class:`ErrorModel`
and returns an :class:`Uncertainty`, which carries provenance so a filter update can
say which traversal, group and bin produced its noise.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import numpy.typing as npt

from app.domain.calibration.metrics import ECE_LEVELS
from app.domain.error_model.contours import mixture_logpdf
from app.domain.errors import CredlocError
from app.domain.types import FloatArray, Gaussian, GaussianMixture, Measurement

FORMAT_NAME = "credloc.error_model"
# 2: a GMM cell may end in the map's wrong-place floor (``floor_weight``), which a
# reader of 1 would count in the cell's covariance; files of 1 read with no floor
# 3: a Gaussian cell's cov may be that of the right-place errors, with the wrong-place
# rate beside it (``wrong_place_rate``), which a reader of 2 would ignore and so take
# every fix as certain to be at the right place; files of 1-2 read with rate 0
FORMAT_VERSION = 3

# reserved group key of the model fitted on all of a traversal's records
POOLED = "*"

#: the fitted grid: the ECE grid plus the 1/2/3-sigma-like levels
DEFAULT_LEVELS: tuple[float, ...] = tuple(sorted(set(ECE_LEVELS) | {0.68, 0.95, 0.997}))

#: per-level status of a bound (stored as these strings in files)
STATUS_OK = "ok"
STATUS_BORROWED = "borrowed"  # too few samples in the bin: bound of a lower-n_kpm bin
STATUS_INSUFFICIENT = "insufficient"  # too few samples anywhere it may come from: +inf
STATUS_NAMES = (STATUS_OK, STATUS_BORROWED, STATUS_INSUFFICIENT)


class ErrorModelFormatError(CredlocError, ValueError):
    """A stored error model or record file that is broken, foreign or too new."""

    code = "error_model_format"


@dataclass(frozen=True, slots=True)
class Provenance:
    """Where an :class:`Uncertainty` came from.

    ``group_used`` is :data:`POOLED` when the requested group was absent or unknown.
    ``n_samples`` counts the cell's own records; ``n_effective`` is the Kish effective
    size of the (possibly shrunk) weighted sample; ``shrinkage`` is the weight of the
    cell's own data (1 for the pooled model, n/(n + kappa) for a group cell).
    """

    traversal: str
    kind: str
    bin_index: int
    group_requested: str | None
    group_used: str
    n_samples: int
    n_effective: float
    shrinkage: float
    format_version: int = FORMAT_VERSION

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for ``Measurement.source`` and logs."""
        return {
            "traversal": self.traversal,
            "kind": self.kind,
            "bin": self.bin_index,
            "group_requested": self.group_requested,
            "group_used": self.group_used,
            "n_samples": self.n_samples,
            "n_effective": self.n_effective,
            "shrinkage": self.shrinkage,
            "error_model_format": self.format_version,
        }


@dataclass(frozen=True, slots=True, eq=False)
class Uncertainty:
    """A fix's error distribution in the map frame, for one query.

    Attributes
    ----------
    kind : "gaussian" | "gmm"
    bin_index, bin_edges : the n_kpm bin, ``[lo, hi)`` (``hi`` is inf for the last bin)
    covariance : (2, 2) zero-mean error covariance ``R Sigma R^T`` (the SPF's R)
    mixture : error mixture in the map frame (the GSF's); one component for the
        Gaussian model, whose mean is zero
    levels : (L,) confidence levels answered
    bounds : (L,) radii sigma_c with P(||delta|| <= sigma_c) >= c (Gaussian model), or
        None (GMM: the region is a density contour, see ``log_thresholds``)
    log_thresholds : (L,) HDR log-density thresholds (GMM), or None
    equivalent_radii : (L,) radius of the disc with the region's area (sharpness)
    status : (L,) "ok" | "borrowed" | "insufficient" per level; an insufficient level
        has an unbounded region (bound inf, threshold -inf)
    radius, prob_within : P(||delta|| <= radius) when a radius was asked for
    provenance : traversal, group, bin and sample counts
    radial_bounds : (L,) the model's own c-quantiles of ||delta|| (GMM: from its fitted
        mixture, for clients that want a radius; the calibrated region is the HDR), or
        None (Gaussian: ``bounds`` are the radii)
    persistent_fraction : share of the covariance that persists from fix to fix
        (``persistence``); a filter carries that part instead of averaging it away
    floor_weight : > 0 when the mixture's last component is the map's wrong-place floor
        (``mixture_fit.with_floor``); ``covariance`` leaves it out
    wrong_place_prob, wrong_place_var : the Gaussian model's probability that the fix
        is a wrong place and the (isotropic) variance of such errors (m^2), beside a
        ``covariance`` of the right-place errors (``wrong_place.py``); 0 when the model
        has none (the covariance then covers them)
    """

    kind: str
    bin_index: int
    bin_edges: tuple[float, float]
    covariance: FloatArray
    mixture: GaussianMixture
    levels: FloatArray
    bounds: FloatArray | None
    log_thresholds: FloatArray | None
    equivalent_radii: FloatArray
    status: tuple[str, ...]
    provenance: Provenance
    radius: float | None = None
    prob_within: float | None = None
    radial_bounds: FloatArray | None = None
    persistent_fraction: float = 0.0
    floor_weight: float = 0.0
    wrong_place_prob: float = 0.0
    wrong_place_var: float = 0.0

    @property
    def insufficient(self) -> bool:
        """True when some requested level could not be bounded from the data."""
        return STATUS_INSUFFICIENT in self.status

    def as_gaussian(self) -> Gaussian:
        """The zero-mean Gaussian N(0, covariance) for an SPF update."""
        return Gaussian(np.zeros(2), self.covariance)

    def wrong_place_cov(self) -> FloatArray | None:
        """The wrong-place error covariance (2, 2), isotropic so in any frame; None when
        the model carries no wrong-place probability."""
        return None if self.wrong_place_prob <= 0.0 else self.wrong_place_var * np.eye(2)

    def core_mixture(self) -> GaussianMixture:
        """``mixture`` without the wrong-place floor (:func:`without_floor`), for
        summaries that would otherwise take its hundreds of metres into every fix."""
        return without_floor(self.mixture, self.floor_weight)

    def to_measurement(self, timestamp: float, position: FloatArray, **source: Any) -> Measurement:
        """The filter's measurement: ``error`` = N(0, covariance), ``error_mixture`` = mixture.

        ``source`` entries (e.g. ``n_kpm``, ``error_model_version``) are added to the
        provenance dict.
        """
        return Measurement(
            timestamp=timestamp,
            position=position,
            error=self.as_gaussian(),
            error_mixture=self.mixture,
            source={**self.provenance.as_dict(), "bin_edges": list(self.bin_edges), **source},
            wrong_place_prob=self.wrong_place_prob,
            wrong_place_cov=self.wrong_place_cov(),
        )

    def _level_index(self, level: float) -> int:
        hits = np.flatnonzero(np.isclose(self.levels, level, rtol=0.0, atol=1e-9))
        if hits.size == 0:
            raise ValueError(f"level {level} was not requested (have {self.levels.tolist()})")
        return int(hits[0])

    def contains(self, delta_map: FloatArray, level: float) -> FloatArray:
        """Whether each map-frame error (m, 2) lies in the level-c region: bool (m,)."""
        i = self._level_index(level)
        pts = np.atleast_2d(np.asarray(delta_map, dtype=np.float64))
        if self.bounds is not None:
            return np.asarray(np.hypot(pts[:, 0], pts[:, 1]) <= self.bounds[i])
        assert self.log_thresholds is not None
        return np.asarray(mixture_logpdf(self.mixture, pts) >= self.log_thresholds[i])


@dataclass(frozen=True, slots=True, eq=False)
class CellSample:
    """The weighted errors one (group, bin) cell is fitted on.

    Attributes
    ----------
    delta : (n, 2) ego-frame errors (may repeat points borrowed from parent cells)
    weights : (n,) non-negative, summing to 1
    n_own : the cell's own record count (before borrowing)
    shrinkage : total weight of the cell's own records (1 when nothing is borrowed)
    """

    delta: FloatArray
    weights: FloatArray
    n_own: int
    shrinkage: float = 1.0

    def __post_init__(self) -> None:
        d = np.asarray(self.delta, dtype=np.float64).reshape(-1, 2)
        w = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != d.shape[0] or d.shape[0] == 0:
            raise ValueError(f"need n >= 1 errors with one weight each, got {d.shape}, {w.shape}")
        if np.any(w < 0) or not np.all(np.isfinite(d)):
            raise ValueError("weights must be non-negative and errors finite")
        object.__setattr__(self, "delta", d)
        object.__setattr__(self, "weights", w / w.sum())

    @classmethod
    def unweighted(cls, delta: FloatArray) -> CellSample:
        d = np.asarray(delta, dtype=np.float64).reshape(-1, 2)
        return cls(d, np.full(d.shape[0], 1.0 / max(d.shape[0], 1)), d.shape[0], 1.0)

    @property
    def norms(self) -> FloatArray:
        return np.hypot(self.delta[:, 0], self.delta[:, 1])

    @property
    def n_effective(self) -> float:
        return float(1.0 / np.sum(self.weights**2))


class ErrorModel(ABC):
    """Contract of a fitted, per-traversal error model (one variant per family module).

    Attributes every variant has: ``kind`` (class constant), ``traversal``,
    ``binning`` (``NkpmBinning``), ``levels`` (L,) the fitted confidence grid, and
    ``cells``: group key -> one fitted cell per bin (:data:`POOLED` always present).
    """

    kind: ClassVar[str]

    @abstractmethod
    def predict(
        self,
        n_kpm: float,
        heading: float,
        *,
        levels: Sequence[float] | None = None,
        radius: float | None = None,
        group: str | None = None,
    ) -> Uncertainty:
        """The error distribution of one fix.

        Parameters
        ----------
        n_kpm : verified keypoint inliers of the winning match (any value: values past
            the edges fall in the first / last bin)
        heading : heading theta (rad) of the matched image; ego -> map is R(theta)
        levels : subset of :attr:`levels` to answer (default: all)
        radius : when given, also answer P(||delta|| <= radius)
        group : group covariate (see ``fit.group_of``); None or an unknown group falls
            back to the pooled model, which the provenance records
        """

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with a format header; the class's ``from_dict`` reads it back."""


T = TypeVar("T")


def select_group(groups: Mapping[str, T], group: str | None) -> tuple[str, T]:
    """The cell set of ``group``, or the pooled one when it is None or unknown."""
    if group is not None and group in groups:
        return group, groups[group]
    return POOLED, groups[POOLED]


def level_index_map(levels: npt.ArrayLike) -> dict[float, int]:
    """Lookup table level -> position, keyed on levels rounded to 9 decimals."""
    return {round(float(c), 9): i for i, c in enumerate(np.asarray(levels).reshape(-1))}


def level_positions(
    index: Mapping[float, int], requested: Sequence[float] | None
) -> npt.NDArray[np.intp]:
    """Positions (k,) of the requested levels in the fitted grid; all when None."""
    if requested is None:
        return np.arange(len(index))
    try:
        return np.array([index[round(float(c), 9)] for c in requested], dtype=np.intp)
    except KeyError as exc:
        raise ValueError(
            f"level {exc.args[0]} is not in the fitted grid {sorted(index)}; refit with it"
        ) from None


def check_levels(levels: npt.ArrayLike) -> FloatArray:
    """Validated, strictly increasing confidence grid in (0, 1)."""
    lv = np.asarray(levels, dtype=np.float64).reshape(-1)
    if lv.size == 0 or np.any((lv <= 0.0) | (lv >= 1.0)) or np.any(np.diff(lv) <= 0):
        raise ValueError(f"levels must be strictly increasing in (0, 1), got {lv.tolist()}")
    return lv


# ---------------------------------------------------------------- file format helpers


def without_floor(mixture: GaussianMixture, floor_weight: float) -> GaussianMixture:
    """``mixture`` without its last component when ``floor_weight`` > 0 (the map's
    wrong-place floor, ``mixture_fit.with_floor``), the rest renormalized."""
    if floor_weight <= 0.0 or mixture.n_components < 2:
        return mixture
    w = mixture.weights[:-1]
    return GaussianMixture(w / w.sum(), mixture.means[:-1], mixture.covs[:-1])


def format_header(kind: str) -> dict[str, Any]:
    return {"format": FORMAT_NAME, "kind": kind, "format_version": FORMAT_VERSION}


def check_header(d: Any, kind: str) -> int:
    """Validate a stored dict's header; returns its format version.

    Raises
    ------
    ErrorModelFormatError
        not a dict, another format or kind, a missing/invalid version, or a version
        newer than this code reads
    """
    if not isinstance(d, Mapping):
        raise ErrorModelFormatError(f"expected a JSON object for {kind}, got {type(d).__name__}")
    if d.get("format") != FORMAT_NAME:
        raise ErrorModelFormatError(f"not a {FORMAT_NAME} file (format={d.get('format')!r})")
    if d.get("kind") != kind:
        raise ErrorModelFormatError(f"expected kind {kind!r}, file has {d.get('kind')!r}")
    version = d.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ErrorModelFormatError(f"{kind}: invalid format_version {version!r}")
    if version > FORMAT_VERSION:
        raise ErrorModelFormatError(
            f"{kind} file has format_version {version}, newer than the supported "
            f"{FORMAT_VERSION}: upgrade credloc to read it"
        )
    return version


@contextmanager
def reading(where: str) -> Iterator[None]:
    """Turn the KeyError/TypeError/ValueError of a malformed dict into a clear format error."""
    try:
        yield
    except ErrorModelFormatError:
        raise
    except KeyError as exc:
        raise ErrorModelFormatError(f"{where}: missing field {exc.args[0]!r}") from exc
    except (TypeError, ValueError, IndexError, AttributeError) as exc:
        raise ErrorModelFormatError(f"{where}: {exc}") from exc


def status_codes(names: Sequence[str]) -> npt.NDArray[np.int8]:
    """Stored status names -> int8 codes (positions in :data:`STATUS_NAMES`)."""
    unknown = [s for s in names if s not in STATUS_NAMES]
    if unknown:
        raise ValueError(f"unknown status {unknown[0]!r}, expected one of {STATUS_NAMES}")
    return np.array([STATUS_NAMES.index(s) for s in names], dtype=np.int8)


def finite_or_none(values: FloatArray) -> list[float | None]:
    """Array -> JSON list, with +-inf written as null (JSON has no infinity)."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(values, dtype=float)]


def none_to(values: Sequence[float | None], fill: float) -> FloatArray:
    """JSON list -> array, null read back as ``fill`` (+inf for bounds, -inf for thresholds)."""
    return np.array([fill if v is None else float(v) for v in values], dtype=np.float64)


def array_of(values: Any, shape: tuple[int, ...], name: str) -> FloatArray:
    """Float array with an exact expected shape (-1 = any length), else ValueError."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != len(shape) or any(
        s not in (-1, a) for s, a in zip(shape, arr.shape, strict=True)
    ):
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr
