"""Single-Gaussian sensor error model: per-bin covariance R and radial bounds sigma_c.

Per (group, bin) cell:

- ``bounds[c]``: conformal radius with ``P(||delta|| <= sigma_c) >= c`` (see
  ``bounds.py``), then made non-increasing in n_kpm by ``enforce_monotone_bounds``.
- ``cov``: the filter's R, *calibrated at* ``cov_level``: a robust shape
  ``S`` (trimmed second moment about zero, a few C-steps), scaled so that the
  chi-square ellipse ``delta^T Sigma^-1 delta <= chi2_2(c_R)`` holds at least a
  fraction ``c_R`` of the cell's errors (conformal rank). Outliers are thereby
  *included* exactly as far as they are in the central ``c_R`` mass: a bin where
  wrong-place fixes are 20 % of the data gets an R wide enough to cover them at
  c_R = 0.95, a bin with 1 % outliers gets an R of the inliers, and the rarer tail is
  left to the filter's chi-square gate. The plain second moment (outliers and all,
  which a single far outlier can blow up by orders of magnitude) is kept as
  ``cov_second_moment`` for diagnostics. Mean zero: a bias shows up in Sigma rather
  than being subtracted, because filters take R as zero-mean noise.
- ``wrong_place_rate`` (with ``separate_wrong_places``, the default): errors beyond
  the map's wrong-place radius (``wrong_place.py``) are not noise around the right
  place, so R is fitted and calibrated on the others, and the cell carries the
  probability that a fix is a wrong place (its own share of far errors, shrunk toward
  the map's rate for the bin, non-increasing in n_kpm) and their spread
  ``wrong_place_var``. The sigma-point filter weighs each fix with both (a
  two-component likelihood), so one wrong place among a bin's records no longer sets
  the width of every fix in it. Without the option (files from before it, and the
  paper's evaluation) R covers the wrong places as far as they are in the central
  ``c_R`` mass and the rate is 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from app.domain.error_model.base import (
    POOLED,
    STATUS_NAMES,
    CellSample,
    ErrorModel,
    Provenance,
    Uncertainty,
    array_of,
    check_header,
    check_levels,
    finite_or_none,
    format_header,
    level_index_map,
    level_positions,
    none_to,
    reading,
    select_group,
    status_codes,
)
from app.domain.error_model.binning import NkpmBinning
from app.domain.error_model.bounds import (
    compress_ecdf,
    ecdf_at,
    ecdf_masses,
    enforce_monotone_bounds,
    weighted_conformal_quantiles,
)
from app.domain.error_model.frames import cov_to_map, trusted_mixture
from app.domain.error_model.wrong_place import (
    GAUSSIAN_FAR_FACTOR,
    WrongPlaceFloor,
    cell_wrong_place_rate,
    raised_non_increasing,
)
from app.domain.types import FloatArray


@dataclass(frozen=True, slots=True)
class GaussianConfig:
    """cov_level: c_R at which R is calibrated; cov_floor: min eigenvalue of R (m^2);
    separate_wrong_places: R from the right-place errors, wrong-place rate beside it;
    far_factor: an error beyond far_factor x the map's median error norm is a wrong
    place (``wrong_place.far_radius``; chosen by cross-validation, docs/filters.md)."""

    cov_level: float = 0.95
    cov_floor: float = 0.25
    trim_steps: int = 3
    ecdf_max_knots: int = 512
    separate_wrong_places: bool = True
    far_factor: float = GAUSSIAN_FAR_FACTOR

    def __post_init__(self) -> None:
        if not 0.0 < self.cov_level < 1.0 or self.cov_floor <= 0.0:
            raise ValueError("cov_level must lie in (0, 1) and cov_floor be > 0")
        if not (math.isfinite(self.far_factor) and self.far_factor > 1.0):
            raise ValueError(f"far_factor must be finite and > 1, got {self.far_factor!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "cov_level": self.cov_level,
            "cov_floor": self.cov_floor,
            "trim_steps": self.trim_steps,
            "ecdf_max_knots": self.ecdf_max_knots,
            "separate_wrong_places": self.separate_wrong_places,
            "far_factor": self.far_factor,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GaussianConfig:
        # files from before: R covers the wrong places; from before far_factor: 10
        return cls(**{"separate_wrong_places": False, "far_factor": 10.0, **d})


# ---------------------------------------------------------------- covariance math


def second_moment(delta: FloatArray, weights: FloatArray) -> FloatArray:
    """Weighted ``sum_i w_i delta_i delta_i^T`` (2, 2) about zero; weights sum to 1."""
    return np.asarray(np.einsum("i,ij,ik->jk", weights, delta, delta))


def mahalanobis_sq(delta: FloatArray, cov: FloatArray) -> FloatArray:
    """``delta_i^T cov^-1 delta_i`` for delta (n, 2): (n,)."""
    sol = np.linalg.solve(cov, delta.T)
    return np.asarray(np.sum(delta.T * sol, axis=0))


def weighted_quantile(values: FloatArray, weights: FloatArray, q: float) -> float:
    """Smallest value whose weighted ECDF reaches ``q`` (no conformal correction)."""
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    k = min(int(np.searchsorted(cum, q * cum[-1] - 1e-12)), values.size - 1)
    return float(values[order][k])


def trimmed_shape(
    delta: FloatArray, weights: FloatArray, inner: float, floor: float, steps: int = 3
) -> FloatArray:
    """Second moment about zero (2, 2) of the innermost ``inner`` fraction, plus ``floor * I``.

    Starts from the Euclidean-innermost points, then C-steps re-trim by Mahalanobis
    distance so the shape follows the anisotropy (along-track wider than cross-track)
    instead of being rounded by the Euclidean cut.
    """
    eye = floor * np.eye(2)
    score = np.hypot(delta[:, 0], delta[:, 1])
    shape = eye
    for _ in range(steps + 1):
        keep = score <= weighted_quantile(score, weights, inner)
        shape = second_moment(delta[keep], weights[keep] / weights[keep].sum()) + eye
        score = mahalanobis_sq(delta, shape)
    return shape


def floor_eigenvalues(cov: FloatArray, floor: float) -> FloatArray:
    """Symmetric ``cov`` with eigenvalues clipped to ``>= floor`` (only ever enlarges)."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    out = (vecs * np.maximum(vals, floor)) @ vecs.T
    return np.asarray(0.5 * (out + out.T))


def calibrated_covariance(
    delta: FloatArray, weights: FloatArray, level: float = 0.95, floor: float = 0.25, steps: int = 3
) -> tuple[FloatArray, bool]:
    """Zero-mean covariance whose chi-square ellipse at ``level`` holds >= ``level`` of the data.

    Parameters
    ----------
    delta : (n, 2) errors; weights : (n,) summing to 1
    level : c_R; floor : minimum eigenvalue (m^2) so step-valued or all-zero data
        cannot give a singular R; steps : C-steps of the trimmed shape

    Returns
    -------
    cov : (2, 2)
    calibrated : False when the cell is too small for a conformal rank at ``level``
        (the scale then comes from the largest distance, the best available)
    """
    shape = trimmed_shape(delta, weights, level, floor, steps)
    d2 = mahalanobis_sq(delta, shape)
    q, ok = weighted_conformal_quantiles(d2, weights, [level])
    scale = float(q[0]) if ok[0] else float(d2.max())
    chi2_level = -2.0 * np.log1p(-level)  # chi-square(2) quantile in closed form
    return floor_eigenvalues(shape * scale / chi2_level, floor), bool(ok[0])


# ---------------------------------------------------------------- per-bin parameters


@dataclass(frozen=True, slots=True, eq=False)
class GaussianBinModel:
    """Fitted parameters of one (group, bin) cell; arrays are over the level grid (L,).

    ``mass_below`` / ``mass_at`` are the cell's ECDF mass strictly below / exactly at
    each bound (used by the tie-aware calibration metrics); ``ecdf_radii`` /
    ``ecdf_probs`` are the compressed ECDF of ||delta|| for ``P(||delta|| <= r)``.
    """

    n_samples: int
    n_effective: float
    shrinkage: float
    cov: FloatArray
    cov_second_moment: FloatArray
    cov_calibrated: bool
    raw_bounds: FloatArray
    bounds: FloatArray
    status: npt.NDArray[np.int8]
    mass_below: FloatArray
    mass_at: FloatArray
    ecdf_radii: FloatArray
    ecdf_probs: FloatArray
    wrong_place_rate: float = 0.0
    wrong_place_var: float = 0.0

    def __post_init__(self) -> None:
        rate, var = float(self.wrong_place_rate), float(self.wrong_place_var)
        if not (0.0 <= rate < 1.0 and math.isfinite(var) and var >= 0.0):
            raise ValueError(f"wrong_place_rate must lie in [0, 1) and wrong_place_var be "
                             f">= 0, got {rate!r}, {var!r}")  # fmt: skip
        object.__setattr__(self, "wrong_place_rate", rate)
        object.__setattr__(self, "wrong_place_var", var)
        n_lv = np.asarray(self.bounds).shape[0]
        for name in ("raw_bounds", "bounds", "mass_below", "mass_at"):
            object.__setattr__(self, name, array_of(getattr(self, name), (n_lv,), name))
        for name in ("cov", "cov_second_moment"):
            object.__setattr__(self, name, array_of(getattr(self, name), (2, 2), name))
        object.__setattr__(self, "status", np.asarray(self.status, dtype=np.int8).reshape(n_lv))
        radii = array_of(self.ecdf_radii, (-1,), "ecdf_radii")
        object.__setattr__(self, "ecdf_radii", radii)
        object.__setattr__(self, "ecdf_probs", array_of(self.ecdf_probs, radii.shape, "ecdf_probs"))

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_samples": self.n_samples,
            "n_effective": self.n_effective,
            "shrinkage": self.shrinkage,
            "cov": self.cov.tolist(),
            "cov_second_moment": self.cov_second_moment.tolist(),
            "cov_calibrated": self.cov_calibrated,
            "bounds": finite_or_none(self.bounds),
            "raw_bounds": finite_or_none(self.raw_bounds),
            "status": [STATUS_NAMES[s] for s in self.status],
            "mass_below": self.mass_below.tolist(),
            "mass_at": self.mass_at.tolist(),
            "ecdf": {"radii": self.ecdf_radii.tolist(), "probs": self.ecdf_probs.tolist()},
            "wrong_place_rate": self.wrong_place_rate,
            "wrong_place_var": self.wrong_place_var,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GaussianBinModel:
        return cls(
            n_samples=int(d["n_samples"]),
            n_effective=float(d["n_effective"]),
            shrinkage=float(d["shrinkage"]),
            cov=np.asarray(d["cov"], dtype=float),
            cov_second_moment=np.asarray(d["cov_second_moment"], dtype=float),
            cov_calibrated=bool(d["cov_calibrated"]),
            raw_bounds=none_to(d["raw_bounds"], np.inf),
            bounds=none_to(d["bounds"], np.inf),
            status=status_codes(d["status"]),
            mass_below=np.asarray(d["mass_below"], dtype=float),
            mass_at=np.asarray(d["mass_at"], dtype=float),
            ecdf_radii=np.asarray(d["ecdf"]["radii"], dtype=float),
            ecdf_probs=np.asarray(d["ecdf"]["probs"], dtype=float),
            # files from before the option: R covers the wrong places, no rate beside it
            wrong_place_rate=float(d.get("wrong_place_rate", 0.0)),
            wrong_place_var=float(d.get("wrong_place_var", 0.0)),
        )


def fit_gaussian_cells(
    cells: Sequence[CellSample],
    levels: npt.ArrayLike,
    config: GaussianConfig,
    floors: Sequence[WrongPlaceFloor] | None = None,
    strength: float = 0.0,
    noise: Sequence[CellSample] | None = None,
) -> tuple[GaussianBinModel, ...]:
    """Fit the cells of one group, ordered by increasing n_kpm, with monotone bounds.

    ``floors`` (per bin: the map's wrong-place rate, spread and radius) with
    ``config.separate_wrong_places``: R from each cell's right-place errors (``noise``:
    the cells built from the right-place records alone; default: each cell without its
    errors beyond the radius) and the wrong-place rate beside it (``strength``
    pseudo-records toward the map's rate), raised to be non-increasing in n_kpm like
    the bounds.
    """
    lv = check_levels(levels)
    raw = np.stack([weighted_conformal_quantiles(c.norms, c.weights, lv)[0] for c in cells])
    bounds, status = enforce_monotone_bounds(raw)
    separate = config.separate_wrong_places and floors is not None
    if not separate:
        return tuple(
            _fit_cell(c, c, raw[i], bounds[i], status[i], config) for i, c in enumerate(cells)
        )
    assert floors is not None
    splits = [right_place_split(c, floors[b], strength) for b, c in enumerate(cells)]
    rates = raised_non_increasing([rate for _, rate in splits])
    noise_cells = [near for near, _ in splits] if noise is None else list(noise)
    return tuple(
        replace(
            _fit_cell(c, noise_cells[i], raw[i], bounds[i], status[i], config),
            wrong_place_rate=float(rates[i]),
            wrong_place_var=float(floors[i].cov[0, 0]),
        )
        for i, c in enumerate(cells)
    )


def right_place_split(
    cell: CellSample, floor: WrongPlaceFloor, strength: float
) -> tuple[CellSample, float]:
    """The cell's right-place errors (within ``floor.radius``; the whole cell when every
    error is beyond it) and its wrong-place rate (``wrong_place.cell_wrong_place_rate``)."""
    far = cell.norms > floor.radius
    far_weight = float(cell.weights[far].sum())
    rate = cell_wrong_place_rate(far_weight, cell.n_effective, floor.rate, strength)
    if not far.any() or far.all():
        return cell, rate
    near = ~far
    return CellSample(cell.delta[near], cell.weights[near], cell.n_own, cell.shrinkage), rate


def _fit_cell(
    cell: CellSample,
    noise: CellSample,
    raw: FloatArray,
    bounds: FloatArray,
    status: npt.NDArray[np.int8],
    config: GaussianConfig,
) -> GaussianBinModel:
    """One cell: R calibrated on ``noise`` (the cell, or its right-place part), bounds
    and ECDF on the whole ``cell``."""
    cov, ok = calibrated_covariance(
        noise.delta, noise.weights, config.cov_level, config.cov_floor, config.trim_steps
    )
    below, at = ecdf_masses(cell.norms, cell.weights, bounds)
    radii, probs = compress_ecdf(cell.norms, cell.weights, config.ecdf_max_knots)
    return GaussianBinModel(
        n_samples=cell.n_own,
        n_effective=cell.n_effective,
        shrinkage=cell.shrinkage,
        cov=cov,
        cov_second_moment=second_moment(cell.delta, cell.weights),
        cov_calibrated=ok,
        raw_bounds=raw,
        bounds=bounds,
        status=status,
        mass_below=below,
        mass_at=at,
        ecdf_radii=radii,
        ecdf_probs=probs,
    )


# ---------------------------------------------------------------- the model


@dataclass(frozen=True, slots=True, eq=False)
class GaussianErrorModel(ErrorModel):
    """Per-traversal Gaussian error model: ``cells[group][bin]`` (see module docstring)."""

    kind: ClassVar[str] = "gaussian"

    traversal: str
    binning: NkpmBinning
    levels: FloatArray
    cells: Mapping[str, tuple[GaussianBinModel, ...]]
    _index: dict[float, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", check_levels(self.levels))
        if POOLED not in self.cells:
            raise ValueError(f"cells must contain the pooled group {POOLED!r}")
        for g, cs in self.cells.items():
            if len(cs) != self.binning.n_bins:
                raise ValueError(f"group {g!r} has {len(cs)} cells for {self.binning.n_bins} bins")
            if any(c.bounds.shape != self.levels.shape for c in cs):
                raise ValueError(f"group {g!r}: bounds do not match the {self.levels.size} levels")
        object.__setattr__(self, "_index", level_index_map(self.levels))

    def predict(
        self,
        n_kpm: float,
        heading: float,
        *,
        levels: Sequence[float] | None = None,
        radius: float | None = None,
        group: str | None = None,
    ) -> Uncertainty:
        """See :meth:`ErrorModel.predict`; P(||delta|| <= radius) is the cell's ECDF."""
        b = self.binning.index(n_kpm)
        used, cells = select_group(self.cells, group)
        cell = cells[b]
        pos = level_positions(self._index, levels)
        cov = cov_to_map(cell.cov, heading)
        bounds = cell.bounds[pos]
        return Uncertainty(
            kind=self.kind,
            bin_index=b,
            bin_edges=self.binning.edges(b),
            covariance=cov,
            mixture=trusted_mixture(np.ones(1), np.zeros((1, 2)), cov[None]),
            levels=self.levels[pos],
            bounds=bounds,
            log_thresholds=None,
            equivalent_radii=bounds,
            status=tuple(STATUS_NAMES[s] for s in cell.status[pos]),
            provenance=Provenance(
                self.traversal,
                self.kind,
                b,
                group,
                used,
                cell.n_samples,
                cell.n_effective,
                cell.shrinkage,
            ),  # fmt: skip
            radius=radius,
            prob_within=None
            if radius is None
            else ecdf_at(cell.ecdf_radii, cell.ecdf_probs, radius),
            wrong_place_prob=cell.wrong_place_rate,
            wrong_place_var=cell.wrong_place_var,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            **format_header("gaussian_error_model"),
            "traversal": self.traversal,
            "binning": self.binning.to_dict(),
            "levels": self.levels.tolist(),
            "groups": {g: [c.to_dict() for c in cs] for g, cs in self.cells.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GaussianErrorModel:
        """Read :meth:`to_dict` output; ErrorModelFormatError if broken or newer."""
        check_header(d, "gaussian_error_model")
        binning = NkpmBinning.from_dict(d.get("binning"))
        with reading(f"gaussian error model {d.get('traversal')!r}"):
            cells = {
                str(g): tuple(GaussianBinModel.from_dict(c) for c in cs)
                for g, cs in d["groups"].items()
            }
            return cls(str(d["traversal"]), binning, np.asarray(d["levels"], dtype=float), cells)
