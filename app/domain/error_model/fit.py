"""Fit one error model per traversal from cross-validation records.

Cells and shrinkage
-------------------
For traversal m (its *key*: the database traversal, or the query traversal with
``fit_on="query"``) the n_kpm bins are fitted on m's records. Each bin b has

- a **pooled** cell (group :data:`POOLED`): all of m's records in b, equal weights;
  it answers queries without (or with an unknown) group;
- one **group** cell per group label g seen anywhere in the records. With few
  traversals, m's own records of kind g are often few or none (leave-one-out over
  three traversals leaves m with pairs of another kind than the queries it serves),
  so the cell is shrunk hierarchically. With ``n_o`` own records (m, g, b), ``n_g``
  records of group g in b's n_kpm range from *every* key, ``n_p`` pooled records of
  (m, b), and ``lambda(n) = n / (n + kappa)``, the cell's error distribution is the
  mixture

      lambda(n_o) F_own + (1 - lambda(n_o)) [lambda(n_g) F_group + (1 - lambda(n_g)) F_pooled]

  i.e. a weighted sample: own records (the key's pair effect), the group across keys
  (the pair-kind effect, which transfers between traversals), and m's pooled bin as
  the last resort. The Gaussian bounds are weighted conformal quantiles of it, the
  GMM is fitted on a systematic resample of it and recalibrated on it. A group cell
  with many own records is the plain per-(m, g) fit; one with none borrows across
  traversals, which is what lines up the error scale of the pairs a model serves.
  (F_group includes m's own records of g: standard partial pooling.)

kappa (``shrinkage_strength``, default 10 pseudo-records) only matters for cells
with fewer than ~100 own records. It trades the sampling noise of a small cell
against the bias of borrowing another pair kind's scale; on synthetic setups where
the kinds differ 4x in scale, kappa = 50 leaked that scale into sparse cells (ECE
7-13 %) while kappa = 5-10 stayed at the sampling-noise level (2-5 %).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from threadpoolctl import threadpool_limits

from app.domain.error_model.base import POOLED, CellSample
from app.domain.error_model.binning import NkpmBinning, make_binning
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.gaussian import GaussianErrorModel, fit_gaussian_cells
from app.domain.error_model.gmm import GmmErrorModel, fit_gmm_cells
from app.domain.error_model.groups import group_labels
from app.domain.error_model.persistence import persistent_fraction
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.traversal import TraversalErrorModel
from app.domain.types import FloatArray

__all__ = ["ErrorModelConfig", "fit_error_models", "fit_traversal", "shrunk_cell"]


def _lam(n: int, kappa: float) -> float:
    if n == 0:
        return 0.0
    return n / (n + kappa)


def shrunk_cell(own: FloatArray, group: FloatArray, pooled: FloatArray, kappa: float) -> CellSample:
    """The weighted sample of a group cell (module docstring).

    Parameters
    ----------
    own : (n_o, 2) the key's errors of this group and bin
    group : (n_g, 2) this group's errors in the bin's n_kpm range, from every key
    pooled : (n_p, 2) the key's errors in the bin, every group (n_p >= 1)
    kappa : prior strength in pseudo-records
    """
    lam_o = _lam(own.shape[0], kappa)
    lam_g = _lam(group.shape[0], kappa)
    parts = [(own, lam_o), (group, (1.0 - lam_o) * lam_g), (pooled, (1.0 - lam_o) * (1.0 - lam_g))]
    parts = [(d, w) for d, w in parts if d.shape[0] > 0 and w > 0.0]
    delta = np.concatenate([d for d, _ in parts])
    weights = np.concatenate([np.full(d.shape[0], w / d.shape[0]) for d, w in parts])
    return CellSample(delta, weights, int(own.shape[0]), lam_o)


def _cells(
    delta: FloatArray,
    bins: npt.NDArray[np.intp],
    own: npt.NDArray[np.bool_],
    labels: npt.NDArray[np.str_],
    groups: Sequence[str],
    n_bins: int,
    kappa: float,
) -> dict[str, list[CellSample]]:
    """Cells of one key: pooled plus one per group, each a list over bins."""
    out: dict[str, list[CellSample]] = {POOLED: [], **{g: [] for g in groups}}
    for b in range(n_bins):
        in_b = bins == b
        pooled = delta[own & in_b]
        out[POOLED].append(CellSample.unweighted(pooled))
        for g in groups:
            in_g = in_b & (labels == g)
            out[g].append(shrunk_cell(delta[in_g & own], delta[in_g], pooled, kappa))
    return out


def describe_records(
    records: ErrorRecords, key: str, config: ErrorModelConfig, binning: NkpmBinning
) -> dict[str, object]:
    """What the model of ``key`` was fitted on (stored in the file's ``data``)."""
    own_col = records.db_traversal if config.fit_on == "db" else records.query_traversal
    partner_col = records.query_traversal if config.fit_on == "db" else records.db_traversal
    cond_col = records.db_condition if config.fit_on == "db" else records.query_condition
    mine = records.select(own_col == key)
    partners = partner_col[own_col == key]
    ok = mine.ok
    labels = group_labels(mine, config.grouping)
    conditions, counts = np.unique(cond_col[own_col == key], return_counts=True)
    return {
        "fit_on": config.fit_on,
        "condition": str(conditions[np.argmax(counts)]) if conditions.size else None,
        "n_records": len(mine),
        "n_fix": int(ok.sum()),
        "n_no_fix": int((~ok).sum()),
        "no_fix_rate": float(np.mean(~ok)) if len(mine) else 0.0,
        "partner_role": "query_traversal" if config.fit_on == "db" else "db_traversal",
        "per_partner": {
            str(p): {
                "fix": int((ok & (partners == p)).sum()),
                "no_fix": int((~ok & (partners == p)).sum()),
            }
            for p in np.unique(partners)
        },
        "per_group": {str(g): int((ok & (labels == g)).sum()) for g in np.unique(labels[ok]) if g},
        "per_bin": binning.counts(mine.n_kpm[ok]).tolist(),
        "n_kpm_range": [int(mine.n_kpm[ok].min()), int(mine.n_kpm[ok].max())] if ok.any() else None,
    }


def fit_traversal(
    records: ErrorRecords, key: str, config: ErrorModelConfig, fitted_at: str | None = None
) -> TraversalErrorModel:
    """The model of one traversal ``key`` (see :func:`fit_error_models`)."""
    ok = records.only_ok()
    keys = ok.db_traversal if config.fit_on == "db" else ok.query_traversal
    own = keys == key
    if not own.any():
        raise ValueError(f"no records with a fix for traversal {key!r} (fit_on={config.fit_on!r})")
    binning = make_binning(ok.n_kpm[own], config.binning)
    labels = group_labels(ok, config.grouping)
    groups = [str(g) for g in np.unique(labels) if g] if config.grouping else []
    cells = _cells(
        ok.err_ego, binning.indices(ok.n_kpm), own, labels, groups, binning.n_bins,
        config.shrinkage_strength,
    )  # fmt: skip
    levels = np.asarray(config.levels)
    gaussian = GaussianErrorModel(
        key,
        binning,
        levels,
        {g: fit_gaussian_cells(cs, levels, config.gaussian) for g, cs in cells.items()},
    )
    gmm = None
    if config.gmm is not None:
        gmm_cells = {g: fit_gmm_cells(cs, levels, config.gmm) for g, cs in cells.items()}
        gmm = GmmErrorModel(key, binning, levels, gmm_cells)
    data = describe_records(records, key, config, binning)
    data["persistence"] = {  # about the centre each model's noise is taken about
        "gaussian": persistent_fraction(records, key, fit_on=config.fit_on, center="zero"),
        "gmm": persistent_fraction(records, key, fit_on=config.fit_on, center="mean"),
    }
    return TraversalErrorModel(key, gaussian, gmm, config, data, fitted_at)


def fit_error_models(
    records: ErrorRecords,
    config: ErrorModelConfig | None = None,
    *,
    fitted_at: str | None = None,
    traversals: Sequence[str] | None = None,
) -> dict[str, TraversalErrorModel]:
    """One :class:`TraversalErrorModel` per traversal.

    Parameters
    ----------
    records : cross-validation records (no-fix records are counted, not fitted)
    config : fitting configuration (default :class:`ErrorModelConfig`)
    fitted_at : timestamp written into each file (the caller's clock, e.g. ISO 8601)
    traversals : keys to fit (default: every key with at least one fix)

    Returns
    -------
    models : traversal -> model; with ``fit_on="db"`` (default) the model of m was
        fitted on the records whose database is m, with ``"query"`` on those whose
        query is m
    """
    config = config or ErrorModelConfig()
    if traversals is None:
        ok = records.only_ok()
        traversals = sorted(
            set((ok.db_traversal if config.fit_on == "db" else ok.query_traversal).tolist())
        )
    # the EM and BLAS calls are on tiny 2-D problems: worker threads only add overhead,
    # and on a busy machine their spin-waiting made fitting ~10x slower
    with threadpool_limits(limits=1):
        return {m: fit_traversal(records, m, config, fitted_at) for m in traversals}
