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

**Records come in pairs, not one by one.** The records of one (query, database)
traversal pair share that pair's offset (lane, map misalignment), so n of them carry
far less than n records' worth of evidence about the key's next pair. ``n_o`` above
is therefore an *effective* count: with the pair correlation rho (the intra-class
correlation of the error between pairs, ``pair_correlation``) a pair with ``n_p``
records counts ``n_p / (1 + (n_p - 1) rho)`` (the survey-sampling design effect; at
most 1 / rho per pair). ``n_g`` stays a record count: the group cell already spans
the pairs of every key, and what it is weighed against is the key's pooled bin, of
other pair kinds; discounting it would move weight to that other kind (on the full
preset it did: snow's Gaussian ECE 8.4 -> 11.7 %). Without the design effect, 17
records of one cross-lane pair were 63 % of a cell (full `paper` preset: sunny_2's top
bin, where the held-out sunny queries land, took its 3.6 m lane offset from them);
with it they are 25 %.
rho is estimated once per fit from the records (:func:`pair_correlation`) unless the
config fixes it; 0 is the independent-records reading of files from before it.

kappa (``shrinkage_strength``, default 10 pseudo-records) only matters for cells
with fewer than ~100 effective own records. It trades the sampling noise of a small cell
against the bias of borrowing another pair kind's scale; on synthetic setups where
the kinds differ 4x in scale, kappa = 50 leaked that scale into sparse cells (ECE
7-13 %) while kappa = 5-10 stayed at the sampling-noise level (2-5 %).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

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
from app.domain.error_model.support import n_kpm_support
from app.domain.error_model.traversal import TraversalErrorModel
from app.domain.error_model.wrong_place import far_radius, right_place_radius, wrong_place_floors
from app.domain.types import FloatArray

__all__ = [
    "ErrorModelConfig",
    "effective_count",
    "fit_error_models",
    "fit_traversal",
    "pair_correlation",
    "pair_offsets",
    "resolved",
    "shrunk_cell",
]

MIN_PAIR_RECORDS = 20  # a pair needs this many fixes to enter the correlation estimate


def _lam(n: float, kappa: float) -> float:
    if n <= 0:
        return 0.0
    return n / (n + kappa)


def pair_ids(records: ErrorRecords) -> npt.NDArray[np.str_]:
    """One label per record naming its (query, database) traversal pair."""
    return np.char.add(np.char.add(records.query_traversal, "\x1f"), records.db_traversal)


def effective_count(pairs: npt.NDArray[np.str_], rho: float) -> float:
    """Independent-record equivalent of records grouped into pairs (design effect).

    A pair of n_p records with intra-pair correlation rho counts
    n_p / (1 + (n_p - 1) rho): n_p when rho = 0, 1 when rho = 1.
    """
    if pairs.size == 0:
        return 0.0
    _, n = np.unique(pairs, return_counts=True)
    return float(np.sum(n / (1.0 + (n - 1.0) * rho)))


def pair_correlation(records: ErrorRecords, min_records: int = MIN_PAIR_RECORDS) -> float:
    """Share of the ego-frame error variance that lies between traversal pairs.

    Robust one-way intra-class correlation over the pairs with at least
    ``min_records`` fixes: between = the count-weighted variance of the pairs' median
    errors, within = the count-weighted mean of their squared MADs (x 1.4826), both
    summed over the two axes; rho = between / (between + within). Medians and MADs keep
    the few wrong-place fixes (hundreds of metres) from deciding it. 0 when fewer than
    two pairs qualify (nothing to compare).
    """
    ok = records.only_ok()
    pairs = pair_ids(ok)
    labels, counts = np.unique(pairs, return_counts=True)
    centers, spreads, weights = [], [], []
    for label, n in zip(labels, counts, strict=True):
        if n < min_records:
            continue
        e = ok.err_ego[pairs == label]
        m = np.median(e, axis=0)
        centers.append(m)
        spreads.append((1.4826 * np.median(np.abs(e - m), axis=0)) ** 2)
        weights.append(float(n))
    if len(centers) < 2:
        return 0.0
    c, w = np.asarray(centers), np.asarray(weights)
    between = float(
        np.sum(np.average((c - np.average(c, axis=0, weights=w)) ** 2, axis=0, weights=w))
    )
    within = float(np.sum(np.average(np.asarray(spreads), axis=0, weights=w)))
    total = between + within
    return between / total if total > 0 else 0.0


def resolved(config: ErrorModelConfig, records: ErrorRecords) -> ErrorModelConfig:
    """``config`` with its pair correlation estimated from ``records`` when unset (from
    the right-place records when the Gaussian model keeps wrong places apart: a share
    of the noise's variance, which wrong places are not)."""
    if config.pair_correlation is not None:
        return config
    if config.gaussian.separate_wrong_places:
        ok = records.only_ok()
        g = config.gaussian
        norms = np.hypot(ok.err_ego[:, 0], ok.err_ego[:, 1])
        radius = right_place_radius(norms, g.cov_floor, g.far_factor)
        records = ok.select(~_beyond(ok.err_ego, radius))
    return replace(config, pair_correlation=round(pair_correlation(records), 4))


def shrunk_cell(
    own: FloatArray,
    group: FloatArray,
    pooled: FloatArray,
    kappa: float,
    n_own: float | None = None,
) -> CellSample:
    """The weighted sample of a group cell (module docstring).

    Parameters
    ----------
    own : (n_o, 2) the key's errors of this group and bin
    group : (n_g, 2) this group's errors in the bin's n_kpm range, from every key
    pooled : (n_p, 2) the key's errors in the bin, every group (n_p >= 1)
    kappa : prior strength in pseudo-records
    n_own : effective count of ``own`` (default: its size, records independent; see
        :func:`effective_count`)
    """
    lam_o = _lam(own.shape[0] if n_own is None else n_own, kappa)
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
    pairs: npt.NDArray[np.str_],
    rho: float,
    fallback: dict[str, list[CellSample]] | None = None,
) -> dict[str, list[CellSample]]:
    """Cells of one key: pooled plus one per group, each a list over bins; a bin with no
    own record takes ``fallback``'s cells (the right-place cells of a bin whose every
    own error is a wrong place take the bin's whole cells)."""
    out: dict[str, list[CellSample]] = {POOLED: [], **{g: [] for g in groups}}
    for b in range(n_bins):
        in_b = bins == b
        pooled = delta[own & in_b]
        if fallback is not None and pooled.shape[0] == 0:
            for g in out:
                out[g].append(fallback[g][b])
            continue
        out[POOLED].append(CellSample.unweighted(pooled))
        for g in groups:
            in_g = in_b & (labels == g)
            mine = in_g & own
            n_own = effective_count(pairs[mine], rho)
            out[g].append(shrunk_cell(delta[mine], delta[in_g], pooled, kappa, n_own=n_own))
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
    config = resolved(config, records)
    assert config.pair_correlation is not None
    ok = records.only_ok()
    keys = ok.db_traversal if config.fit_on == "db" else ok.query_traversal
    own = keys == key
    if not own.any():
        raise ValueError(f"no records with a fix for traversal {key!r} (fit_on={config.fit_on!r})")
    binning = make_binning(ok.n_kpm[own], config.binning)
    labels = group_labels(ok, config.grouping)
    groups = [str(g) for g in np.unique(labels) if g] if config.grouping else []
    cell_args = (config.shrinkage_strength, pair_ids(ok), config.pair_correlation)
    bins = binning.indices(ok.n_kpm)
    cells = _cells(ok.err_ego, bins, own, labels, groups, binning.n_bins, *cell_args)
    levels = np.asarray(config.levels)
    # from every traversal's records: wrong places are too rare for one cell
    g_floors = wrong_place_floors(ok.err_ego, bins, binning.n_bins, config.gaussian.cov_floor,
                                  config.gaussian.far_factor)  # fmt: skip
    separate = config.gaussian.separate_wrong_places
    noise = cells
    if separate:  # R from the right-place records only: the same cells without the far ones
        near = ~_beyond(ok.err_ego, g_floors[0].radius)
        noise = _cells(ok.err_ego[near], bins[near], own[near], labels[near], groups,
                       binning.n_bins, config.shrinkage_strength, cell_args[1][near],
                       config.pair_correlation, fallback=cells)  # fmt: skip
    gaussian = GaussianErrorModel(
        key,
        binning,
        levels,
        {
            g: fit_gaussian_cells(
                cs,
                levels,
                config.gaussian,
                g_floors if separate else None,
                config.shrinkage_strength,
                noise[g],
            )  # fmt: skip
            for g, cs in cells.items()
        },
    )
    gmm = None
    if config.gmm is not None:
        floors = None
        if config.gmm.tail_component and config.gmm.wrong_place_floor:
            # from every traversal's records: wrong places are too rare for one cell
            floors = wrong_place_floors(
                ok.err_ego, binning.indices(ok.n_kpm), binning.n_bins, config.gmm.reg_covar
            )
        gmm_cells = {
            g: fit_gmm_cells(cs, levels, config.gmm, floors, config.shrinkage_strength)
            for g, cs in cells.items()
        }
        gmm = GmmErrorModel(key, binning, levels, gmm_cells)
    data = describe_records(records, key, config, binning)
    # what the support flag's inlier cue judges a fix by (error_model/support.py): the
    # n_kpm of the cell's own records
    pid = pair_ids(ok)
    cues = {g: n_kpm_support(ok.n_kpm[own & (labels == g)], pid[own & (labels == g)])
            for g in groups}  # fmt: skip
    cues[POOLED] = n_kpm_support(ok.n_kpm[own], pid[own])
    data["n_kpm_support"] = cues
    # the share of R that persists, so of the right-place errors when R is theirs
    far = _beyond(records.err_ego, g_floors[0].radius) if separate else None
    data["persistence"] = {  # about the centre each model's noise is taken about
        "gaussian": persistent_fraction(
            records, key, fit_on=config.fit_on, center="zero", exclude=far
        ),  # fmt: skip
        "gmm": persistent_fraction(records, key, fit_on=config.fit_on, center="mean"),
    }
    return TraversalErrorModel(key, gaussian, gmm, config, data, fitted_at)


MIN_OFFSET_RECORDS = 50  # fixes a pair needs for its median offset to be stored


PAIR_KPM_QUANTILES = 21  # n_kpm quantiles stored per pair (0, 5, ..., 100 %)


def pair_offsets(
    records: ErrorRecords, min_records: int = MIN_OFFSET_RECORDS, floor: float = 0.25
) -> list[dict[str, Any]]:
    """Every (query, database) traversal pair with at least ``min_records`` fixes: its
    median ego-frame error (the pair's lane and misalignment offset) and the covariance
    of its right-place errors about it (beyond the map's wrong-place radius of the
    deviations, ``wrong_place.far_radius``, left out; eigenvalues at least ``floor``
    m^2). From every pair's records (``records="pairs"``), not only the winners, so
    the kinds a map's winners avoid (another lane) are among them; stored as the
    models' ``data["pair_offsets"]`` by ``pipeline.modelbuild.fit_models``, each with
    the quantiles of its n_kpm (``n_kpm_quantiles``: how well that kind of pair matches,
    which ``support.pair_offset_weights`` weighs a flagged fix's alternatives by)."""
    ok = records.only_ok()
    pid = pair_ids(ok)
    out: list[dict[str, Any]] = []
    for p in np.unique(pid):
        e = ok.err_ego[pid == p]
        if e.shape[0] < min_records:
            continue
        o = np.median(e, axis=0)
        d = e - o
        norms = np.hypot(d[:, 0], d[:, 1])
        d = d[norms <= far_radius(norms, floor)]
        w, v = np.linalg.eigh(np.cov(d.T) if d.shape[0] > 2 else np.eye(2) * floor)
        cov = (v * np.maximum(w, floor)) @ v.T
        q, m = str(p).split("\x1f")
        k = np.quantile(ok.n_kpm[pid == p].astype(float), np.linspace(0.0, 1.0, PAIR_KPM_QUANTILES))
        out.append({"pair": f"{q}->{m}", "n": int(e.shape[0]),
                    "offset": [round(float(x), 4) for x in o],
                    "cov": [[round(float(x), 5) for x in row] for row in cov],
                    "n_kpm_quantiles": [round(float(x), 2) for x in k]})  # fmt: skip
    return out


def _beyond(err: FloatArray, radius: float) -> npt.NDArray[np.bool_]:
    """Rows (n,) whose error norm exceeds ``radius`` (no-fix rows, NaN, never do)."""
    with np.errstate(invalid="ignore"):
        return np.asarray(np.hypot(err[:, 0], err[:, 1]) > radius)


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
    config = resolved(config or ErrorModelConfig(), records)  # one rho for every key
    if traversals is None:
        ok = records.only_ok()
        traversals = sorted(
            set((ok.db_traversal if config.fit_on == "db" else ok.query_traversal).tolist())
        )
    # the EM and BLAS calls are on tiny 2-D problems: worker threads only add overhead,
    # and on a busy machine their spin-waiting made fitting ~10x slower
    with threadpool_limits(limits=1):
        return {m: fit_traversal(records, m, config, fitted_at) for m in traversals}
