"""Score held-out records against fitted error models (input to ``calibration.metrics``).

Each record with a fix is answered by the model of its *database* traversal (the model
used at query time, for either ``fit_on``), in the bin of its n_kpm and the group of
its (db, query) conditions, exactly as :meth:`ErrorModel.predict` would; the work is
vectorised per (group, bin) cell and done in the ego frame (regions are rotation
invariant: norms and log-densities do not change under R(theta)).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from app.domain.calibration.metrics import CoverageScores
from app.domain.error_model.base import POOLED
from app.domain.error_model.bounds import tie_tolerance
from app.domain.error_model.contours import mixture_logpdf
from app.domain.error_model.gaussian import GaussianBinModel
from app.domain.error_model.gmm import GmmBinModel
from app.domain.error_model.groups import group_labels
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.traversal import TraversalErrorModel
from app.domain.types import FloatArray

_FIELDS = ("inside", "tie", "mass_inside", "mass_on", "radius")


def _gaussian_cell(cell: GaussianBinModel, delta: FloatArray) -> dict[str, np.ndarray]:
    e = np.hypot(delta[:, 0], delta[:, 1])[:, None]
    b = cell.bounds[None, :]
    tie = np.abs(e - b) <= tie_tolerance(b)
    m = e.shape[0]
    return {
        "inside": (e < b) & ~tie,
        "tie": tie,
        "mass_inside": np.broadcast_to(cell.mass_below, (m, b.size)),
        "mass_on": np.broadcast_to(cell.mass_at, (m, b.size)),
        "radius": np.broadcast_to(cell.bounds, (m, b.size)),
    }


def _gmm_cell(
    cell: GmmBinModel, delta: FloatArray, mode: str, levels: FloatArray
) -> dict[str, np.ndarray]:
    lp = mixture_logpdf(cell.mixture, delta)[:, None]
    t = cell.thresholds(mode)[None, :]
    tie = np.abs(lp - t) <= tie_tolerance(t)
    m = lp.shape[0]
    if mode == "conformal":
        mass_in, mass_on, radius = cell.mass_above, cell.mass_at, cell.eq_radius_conformal
    else:
        # the raw contour holds exactly c of a continuous mixture, nothing on it
        mass_in, mass_on, radius = levels, np.zeros_like(levels), cell.eq_radius_raw
    return {
        "inside": (lp > t) & ~tie,
        "tie": tie,
        "mass_inside": np.broadcast_to(mass_in, (m, t.size)),
        "mass_on": np.broadcast_to(mass_on, (m, t.size)),
        "radius": np.broadcast_to(radius, (m, t.size)),
    }


def score_records(
    models: Mapping[str, TraversalErrorModel],
    records: ErrorRecords,
    *,
    kind: str = "gaussian",
    hdr_mode: str | None = None,
    use_groups: bool = True,
) -> CoverageScores:
    """Coverage facts of every fixed record under its database traversal's model.

    Parameters
    ----------
    models : traversal -> fitted model (must cover every db traversal in ``records``)
    records : held-out records; no-fix records are skipped
    kind : "gaussian" (||delta|| <= sigma_c) or "gmm" (delta in the HDR)
    hdr_mode : GMM contours, "conformal" or "raw" (default: the model's own)
    use_groups : False answers every record from the pooled cells

    Returns
    -------
    scores : rows in the order of ``records.only_ok()``
    """
    ok = records.only_ok()
    first = next(iter(models.values()))
    levels = first.levels
    parts: dict[str, np.ndarray] = {f: np.zeros((len(ok), levels.size)) for f in _FIELDS}
    parts["inside"], parts["tie"] = parts["inside"].astype(bool), parts["tie"].astype(bool)
    for key in np.unique(ok.db_traversal):
        if key not in models:
            raise ValueError(f"no error model for database traversal {key!r}")
        model = models[key]
        rows = np.flatnonzero(ok.db_traversal == key)
        sub = ok.select(rows)
        labels = group_labels(sub, model.config.grouping) if use_groups else np.full(rows.size, "")
        _score_traversal(model, sub, labels, rows, kind, hdr_mode, parts)
    return CoverageScores(
        levels,
        parts["inside"],
        parts["tie"],
        parts["mass_inside"],
        parts["mass_on"],
        parts["radius"],
    )


def _score_traversal(
    model: TraversalErrorModel,
    sub: ErrorRecords,
    labels: np.ndarray,
    rows: np.ndarray,
    kind: str,
    hdr_mode: str | None,
    parts: dict[str, np.ndarray],
) -> None:
    source = model.model(kind)
    cells = source.cells  # type: ignore[attr-defined]
    mode = hdr_mode or str(getattr(source, "hdr_mode", "conformal"))
    bins = model.binning.indices(sub.n_kpm)
    used = np.where(np.isin(labels, [g for g in cells if g != POOLED]), labels, POOLED)
    for g in np.unique(used):
        for b in np.unique(bins[used == g]):
            sel = np.flatnonzero((used == g) & (bins == b))
            cell = cells[str(g)][int(b)]
            delta = sub.err_ego[sel]
            if kind == "gaussian":
                out = _gaussian_cell(cell, delta)
            else:
                out = _gmm_cell(cell, delta, mode, model.levels)
            for f in _FIELDS:
                parts[f][rows[sel]] = out[f]
