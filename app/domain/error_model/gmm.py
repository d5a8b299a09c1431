"""Gaussian-mixture sensor error model: per-bin GMM of delta_ego and its HDR contours.

Per (group, bin) cell a scikit-learn ``GaussianMixture`` (full covariances, fixed
``random_state``) is fitted on the ego-frame errors (``mixture_fit.fit_mixture``):
K components in total (default 3) or, with ``select="bic"``, the K in 1..K of lowest
BIC. Far outliers (wrong place) get one zero-mean broad component and EM fits the
rest. ``reg_covar`` (m^2) is added to every component's covariance: on step-valued
data (a third or more of the errors exactly 0) a free fit puts a component of
vanishing variance on the zeros, whose density then dominates every contour; the
floor keeps each component at least ``sqrt(reg_covar)`` wide.

For each confidence c two highest-density regions ``{log p >= t_c}`` are stored:

- ``raw``: the region of probability c under the fitted mixture (Monte Carlo with a
  fixed seed, ``contours.hdr_log_thresholds``); exact only if the GMM is right.
- ``conformal`` (the default at query time): t_c recalibrated on the cell's own
  errors so that at least a fraction c of them, at rank ceil((n + 1) c), lie inside
  (``contours.conformal_log_thresholds``). This makes the GMM calibrated like the
  Gaussian bounds while keeping its shape. The mixture is fitted on the same errors,
  so this is in-sample recalibration: slightly optimistic for tiny cells, which the
  ``min_per_component`` rule keeps from having many components.

Everything that needs sampling (thresholds, region areas, the error-norm CDF used for
``P(||delta|| <= r)``) is computed at fit time, so a query is a rotation and lookups.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from app.domain.error_model.base import (
    POOLED,
    STATUS_NAMES,
    STATUS_OK,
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
    without_floor,
)
from app.domain.error_model.binning import NkpmBinning
from app.domain.error_model.bounds import INSUFFICIENT, OK
from app.domain.error_model.contours import (
    conformal_log_thresholds,
    hdr_areas,
    mixture_logpdf,
    sample_with_log_density,
)
from app.domain.error_model.frames import cov_to_map, mixture_to_map
from app.domain.error_model.mixture_fit import (
    GmmConfig,
    WrongPlaceFloor,
    fit_mixture,
    fit_points,
    mixture_second_moment,
    with_floor,
)
from app.domain.types import FloatArray, GaussianMixture

HDR_MODES = ("conformal", "raw")


# ---------------------------------------------------------------- per-bin parameters


@dataclass(frozen=True, slots=True, eq=False)
class GmmBinModel:
    """One (group, bin) cell: the ego-frame mixture and both HDR variants over (L,).

    ``status`` refers to the conformal thresholds (the raw ones always exist);
    ``mass_above`` / ``mass_at`` are the fitting data's weight strictly inside / on the
    conformal contour (tie-aware metrics); ``norm_quantiles`` (K,) are quantiles of
    ||delta|| under the mixture at evenly spaced probabilities.
    """

    n_samples: int
    n_effective: float
    shrinkage: float
    mixture: GaussianMixture
    converged: bool
    bic: float
    log_thresholds_raw: FloatArray
    log_thresholds_conformal: FloatArray
    status: npt.NDArray[np.int8]
    mass_above: FloatArray
    mass_at: FloatArray
    eq_radius_raw: FloatArray
    eq_radius_conformal: FloatArray
    norm_quantiles: FloatArray
    floor_weight: float = 0.0  # > 0: the last component is the map's wrong-place floor
    second_moment: FloatArray = field(init=False, repr=False)
    norm_probs: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "floor_weight", float(self.floor_weight))
        if not 0.0 <= self.floor_weight < 1.0:
            raise ValueError(f"floor_weight must lie in [0, 1), got {self.floor_weight}")
        if self.floor_weight > 0.0 and self.mixture.n_components < 2:
            raise ValueError("a cell with a wrong-place floor needs another component")
        object.__setattr__(self, "second_moment", mixture_second_moment(self.core()))
        n_lv = np.asarray(self.log_thresholds_raw).shape[0]
        for name in (
            "log_thresholds_raw", "log_thresholds_conformal", "mass_above", "mass_at",
            "eq_radius_raw", "eq_radius_conformal",
        ):  # fmt: skip
            object.__setattr__(self, name, array_of(getattr(self, name), (n_lv,), name))
        object.__setattr__(self, "status", np.asarray(self.status, dtype=np.int8).reshape(n_lv))
        q = array_of(self.norm_quantiles, (-1,), "norm_quantiles")
        object.__setattr__(self, "norm_quantiles", q)
        object.__setattr__(self, "norm_probs", np.linspace(0.0, 1.0, q.size))

    def core(self) -> GaussianMixture:
        """The mixture without the wrong-place floor: what the error is when the fix is
        not a wrong place. Its second moment is the cell's covariance (the SPF's R and
        the share a filter carries as persistent), so a floor of weight 1e-5 and a
        spread of hundreds of metres does not widen every fix."""
        return without_floor(self.mixture, self.floor_weight)

    def thresholds(self, mode: str) -> FloatArray:
        return self.log_thresholds_conformal if mode == "conformal" else self.log_thresholds_raw

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_samples": self.n_samples,
            "n_effective": self.n_effective,
            "shrinkage": self.shrinkage,
            "mixture": self.mixture.to_dict(),
            "converged": self.converged,
            "bic": self.bic,
            "log_thresholds_raw": self.log_thresholds_raw.tolist(),
            "log_thresholds_conformal": finite_or_none(self.log_thresholds_conformal),
            "status": [STATUS_NAMES[s] for s in self.status],
            "mass_above": self.mass_above.tolist(),
            "mass_at": self.mass_at.tolist(),
            "eq_radius_raw": self.eq_radius_raw.tolist(),
            "eq_radius_conformal": finite_or_none(self.eq_radius_conformal),
            "norm_quantiles": self.norm_quantiles.tolist(),
            "floor_weight": self.floor_weight,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GmmBinModel:
        return cls(
            n_samples=int(d["n_samples"]),
            n_effective=float(d["n_effective"]),
            shrinkage=float(d["shrinkage"]),
            mixture=GaussianMixture.from_dict(d["mixture"]),
            converged=bool(d["converged"]),
            bic=float(d["bic"]),
            log_thresholds_raw=np.asarray(d["log_thresholds_raw"], dtype=float),
            log_thresholds_conformal=none_to(d["log_thresholds_conformal"], -np.inf),
            status=status_codes(d["status"]),
            mass_above=np.asarray(d["mass_above"], dtype=float),
            mass_at=np.asarray(d["mass_at"], dtype=float),
            eq_radius_raw=np.asarray(d["eq_radius_raw"], dtype=float),
            eq_radius_conformal=none_to(d["eq_radius_conformal"], np.inf),
            norm_quantiles=np.asarray(d["norm_quantiles"], dtype=float),
            floor_weight=float(d.get("floor_weight", 0.0)),  # files from before: none
        )


def fit_gmm_cell(
    cell: CellSample,
    levels: npt.ArrayLike,
    config: GmmConfig,
    floor: WrongPlaceFloor | None = None,
    strength: float = 0.0,
) -> GmmBinModel:
    """Fit one cell: mixture, raw and conformal HDR thresholds, areas, norm CDF.

    ``floor``: a cell whose mixture has no component a quarter as broad as the map's
    wrong-place spread (its errors held no wrong place) still gets the map's
    wrong-place component, shrunk by its own evidence (``mixture_fit.with_floor``,
    ``strength`` pseudo-records): that none of 200 fixes was a wrong place does not
    make the 201st certain, and a mixture without such a component makes a
    Gaussian-sum filter follow a 370 m jump as if it were +-5 m.
    """
    lv = check_levels(levels)
    points = fit_points(cell, config.max_fit_points, config.random_state)
    mixture, converged, bic = fit_mixture(points, config)
    floor_weight = 0.0
    if floor is not None and config.tail_component:
        broadest = float(np.max(np.trace(mixture.covs, axis1=1, axis2=2)))
        if broadest < 0.25 * float(np.trace(floor.cov)):
            mixture, floor_weight = with_floor(mixture, floor, cell.n_effective, strength)
    draws, draw_logp = sample_with_log_density(mixture, config.hdr_samples, config.hdr_seed)
    # the same quantile rule as contours.hdr_log_thresholds, on the same draws
    raw = np.asarray(np.quantile(np.sort(draw_logp), 1.0 - lv))
    conf, ok, above, at = conformal_log_thresholds(
        mixture_logpdf(mixture, cell.delta), cell.weights, lv
    )
    norms = np.hypot(draws[:, 0], draws[:, 1])
    return GmmBinModel(
        n_samples=cell.n_own,
        n_effective=cell.n_effective,
        shrinkage=cell.shrinkage,
        mixture=mixture,
        converged=converged,
        bic=bic,
        log_thresholds_raw=raw,
        log_thresholds_conformal=conf,
        status=np.where(ok, OK, INSUFFICIENT).astype(np.int8),
        mass_above=above,
        mass_at=at,
        eq_radius_raw=np.sqrt(hdr_areas(draw_logp, raw) / np.pi),
        eq_radius_conformal=np.sqrt(hdr_areas(draw_logp, conf) / np.pi),
        norm_quantiles=np.quantile(norms, np.linspace(0.0, 1.0, config.norm_knots)),
        floor_weight=floor_weight,
    )


def fit_gmm_cells(
    cells: Sequence[CellSample],
    levels: npt.ArrayLike,
    config: GmmConfig,
    floors: Sequence[WrongPlaceFloor] | None = None,
    strength: float = 0.0,
) -> tuple[GmmBinModel, ...]:
    """Fit the cells of one group (no monotone rule: regions are shapes, not radii);
    ``floors`` per bin (see :func:`fit_gmm_cell`)."""
    return tuple(
        fit_gmm_cell(c, levels, config, None if floors is None else floors[b], strength)
        for b, c in enumerate(cells)
    )


# ---------------------------------------------------------------- the model


@dataclass(frozen=True, slots=True, eq=False)
class GmmErrorModel(ErrorModel):
    """Per-traversal GMM error model: ``cells[group][bin]``; ``hdr_mode`` picks the contours."""

    kind: ClassVar[str] = "gmm"

    traversal: str
    binning: NkpmBinning
    levels: FloatArray
    cells: Mapping[str, tuple[GmmBinModel, ...]]
    hdr_mode: str = "conformal"
    _index: dict[float, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", check_levels(self.levels))
        if self.hdr_mode not in HDR_MODES:
            raise ValueError(f"hdr_mode must be one of {HDR_MODES}, got {self.hdr_mode!r}")
        if POOLED not in self.cells:
            raise ValueError(f"cells must contain the pooled group {POOLED!r}")
        for g, cs in self.cells.items():
            if len(cs) != self.binning.n_bins:
                raise ValueError(f"group {g!r} has {len(cs)} cells for {self.binning.n_bins} bins")
            if any(c.log_thresholds_raw.shape != self.levels.shape for c in cs):
                raise ValueError(
                    f"group {g!r}: thresholds do not match the {self.levels.size} levels"
                )
        object.__setattr__(self, "_index", level_index_map(self.levels))

    def with_hdr_mode(self, mode: str) -> GmmErrorModel:
        """The same model answering with the ``"raw"`` or ``"conformal"`` contours."""
        return replace(self, hdr_mode=mode)

    def predict(
        self,
        n_kpm: float,
        heading: float,
        *,
        levels: Sequence[float] | None = None,
        radius: float | None = None,
        group: str | None = None,
    ) -> Uncertainty:
        """See :meth:`ErrorModel.predict`; P(||delta|| <= r) is the fit-time Monte Carlo CDF."""
        b = self.binning.index(n_kpm)
        used, cells = select_group(self.cells, group)
        cell = cells[b]
        pos = level_positions(self._index, levels)
        conformal = self.hdr_mode == "conformal"
        radii = (cell.eq_radius_conformal if conformal else cell.eq_radius_raw)[pos]
        status = (
            tuple(STATUS_NAMES[s] for s in cell.status[pos])
            if conformal
            else (STATUS_OK,) * pos.size
        )
        prob = None
        if radius is not None:
            prob = float(np.interp(radius, cell.norm_quantiles, cell.norm_probs))
        return Uncertainty(
            kind=self.kind,
            bin_index=b,
            bin_edges=self.binning.edges(b),
            covariance=cov_to_map(cell.second_moment, heading),
            mixture=mixture_to_map(cell.mixture, heading),
            levels=self.levels[pos],
            bounds=None,
            log_thresholds=cell.thresholds(self.hdr_mode)[pos],
            equivalent_radii=radii,
            status=status,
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
            prob_within=prob,
            radial_bounds=np.interp(self.levels[pos], cell.norm_probs, cell.norm_quantiles),
            floor_weight=cell.floor_weight,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            **format_header("gmm_error_model"),
            "traversal": self.traversal,
            "hdr_mode": self.hdr_mode,
            "binning": self.binning.to_dict(),
            "levels": self.levels.tolist(),
            "groups": {g: [c.to_dict() for c in cs] for g, cs in self.cells.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GmmErrorModel:
        """Read :meth:`to_dict` output; ErrorModelFormatError if broken or newer."""
        check_header(d, "gmm_error_model")
        binning = NkpmBinning.from_dict(d.get("binning"))
        with reading(f"gmm error model {d.get('traversal')!r}"):
            cells = {
                str(g): tuple(GmmBinModel.from_dict(c) for c in cs) for g, cs in d["groups"].items()
            }
            levels = np.asarray(d["levels"], dtype=float)
            return cls(str(d["traversal"]), binning, levels, cells, str(d["hdr_mode"]))
