"""Wrong places: the map-wide chance that a fix in an n_kpm bin is at another place.

A fix that verifies against the wrong place is not a large draw of the noise around
the right one: its error is tens to hundreds of metres, and how often it happens
depends on the bin. Both error models keep it apart from the noise:

- the GMM gives a cell without a broad component the map's wrong-place component
  (``mixture_fit.with_floor``);
- the Gaussian model fits its covariance R on the right-place errors only and carries
  the cell's wrong-place probability beside it (``cell_wrong_place_rate``), which the
  sigma-point filter uses as a two-component likelihood (``filters/spf.py``). One
  outlier in a bin then cannot set the width of every fix in it.

"Far" is one map-wide radius, ``FAR_FACTOR`` times the median error norm of every
traversal's records (at least ``10 sqrt(floor)``): errors beyond it are wrong places.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

FAR_FACTOR = 10.0  # an error beyond 10x the map's median error is a wrong place
# the Gaussian model's radius (GaussianConfig.far_factor): chosen by cross-validation
# over Gardens Point traversals (docs/filters.md, "Product defaults"); the GMM's floor
# keeps FAR_FACTOR
GAUSSIAN_FAR_FACTOR = 3.0


@dataclass(frozen=True, slots=True)
class WrongPlaceFloor:
    """The map-wide chance that a fix in one n_kpm bin is a wrong place, and its spread.

    ``rate`` is the Jeffreys estimate ``(n_far + 1/2) / (n + 1)`` over every traversal's
    records in the bin, made non-increasing in n_kpm (a fix with more verified matches
    is never likelier to be a wrong place); ``cov`` the zero-mean second moment of all
    far errors of the map (isotropic); ``radius`` (m) the norm beyond which an error
    counts as far.
    """

    rate: float
    cov: FloatArray
    radius: float = float("inf")


def far_radius(norms: FloatArray, floor: float, factor: float = FAR_FACTOR) -> float:
    """The map's wrong-place radius: ``factor`` x the median error norm, at least
    ``factor sqrt(floor)`` (step-valued errors, half of them exactly 0, have a median
    of 0)."""
    median = float(np.median(norms)) if norms.size else 0.0
    return max(factor * median, factor * float(np.sqrt(floor)))


def right_place_radius(norms: FloatArray, floor: float, factor: float) -> float:
    """The Gaussian model's wrong-place radius: ``factor`` x the median norm of the
    errors inside the map's wrong-place radius (:func:`far_radius`).

    Taking the median of those only makes the radius, and so R, exactly independent
    of how many errors lie far beyond it: adding wrong places tens of metres away
    leaves every right-place error on the same side.
    """
    near = norms[norms <= far_radius(norms, floor)]
    return far_radius(near, floor, factor)


def wrong_place_floors(
    err: FloatArray,
    bins: npt.NDArray[np.intp],
    n_bins: int,
    floor: float,
    factor: float | None = None,
) -> list[WrongPlaceFloor]:
    """Per bin floors from every record's error (n, 2) and bin index (n,).

    Far = beyond :func:`far_radius` (``factor`` None: the GMM's floor) or
    :func:`right_place_radius` with ``factor`` (the Gaussian model); with no far error
    anywhere the spread is that radius times 10.
    """
    norms = np.hypot(err[:, 0], err[:, 1])
    radius = (
        far_radius(norms, floor) if factor is None else right_place_radius(norms, floor, factor)
    )
    far = norms > radius
    spread = float(np.mean(norms[far] ** 2)) / 2.0 if far.any() else (10.0 * radius) ** 2
    n = np.bincount(bins, minlength=n_bins).astype(float)
    k = np.bincount(bins[far], minlength=n_bins).astype(float)
    rate = raised_non_increasing((k + 0.5) / (n + 1.0))
    cov = max(spread, floor) * np.eye(2)
    return [WrongPlaceFloor(float(r), cov, radius) for r in rate]


def raised_non_increasing(values: npt.ArrayLike) -> FloatArray:
    """Non-increasing in the bin index by raising only: ``v_i <- max_{j >= i} v_j``.

    The same rule as the bounds (``bounds.enforce_monotone_bounds``): a bin's rate is
    never lowered toward its neighbours, as pooling adjacent violators would do, so a
    bin whose own records saw wrong places keeps at least their rate.
    """
    return np.maximum.accumulate(np.asarray(values, dtype=np.float64)[::-1])[::-1]


def cell_wrong_place_rate(
    far_weight: float, n_effective: float, map_rate: float, strength: float
) -> float:
    """A cell's wrong-place probability: its own weighted share of far errors
    (``far_weight`` of weights summing to 1, from ``n_effective`` records) shrunk toward
    the map's rate for the bin with ``strength`` pseudo-records,
    ``(n_eff far_weight + strength map_rate) / (n_eff + strength)``.

    A cell with no far error keeps the map's rate shrunk by its evidence, exactly the
    GMM floor's weight (``mixture_fit.with_floor``).
    """
    n = max(float(n_effective), 0.0)
    if n + strength <= 0.0:
        return float(map_rate)
    return float((n * far_weight + strength * map_rate) / (n + strength))
