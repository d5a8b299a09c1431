"""How much of a traversal's fix error persists from one fix to the next.

A fix's error is not fresh noise every frame. Against one map traversal it is mostly
an offset that stays for many frames: the lateral distance between the two lanes
driven, the two traversals' map misalignment, a stretch of wrong places. A filter
that treats every fix as independent averages that offset down as if it were noise,
and its posterior ends up tight around a biased mean (overconfident).

``persistent_fraction`` measures the offset's share of the error variance from the
cross-validation records themselves: the autocorrelation of the error vectors of
consecutive fixes won by the same traversal, averaged over a few lags,

    rho = mean_k  sum_t <e_t - mu, e_{t+k} - mu>  /  sum_t (|e_t - mu|^2 + |e_{t+k} - mu|^2) / 2

with mu the centre the filter's noise is taken about. The Gaussian model's R is a
second moment about *zero* (a bias is in R, not subtracted), so its share is measured
about zero (``center="zero"``): the traversal's mean offset is itself an error that
persists, and leaving it out (as ``center="mean"`` does) would call that part of R
white. The GMM's components carry their own means, which the Gaussian-sum filter
subtracts, so its share is measured about the traversal's mean error
(``center="mean"``). The filters then split each fix's covariance
into a persistent part rho * R, carried beside the state and added to the reported
position covariance, and a white part (1 - rho) * R, used in the update (a
"consider" treatment of a bias that cannot be estimated from position fixes alone).

Records must keep each query traversal's rows in frame order (the cross-validation
collectors do, no-fix rows included), so that consecutive rows are consecutive
frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.error_model.records import ErrorRecords

DEFAULT_LAGS = (1, 2, 5, 10)
MAX_FRACTION = 0.95  # a filter must keep some white noise to update at all
MIN_PAIRS = 50
CENTERS = ("zero", "mean")


def persistent_fraction(
    records: ErrorRecords,
    traversal: str,
    lags: Sequence[int] = DEFAULT_LAGS,
    min_pairs: int = MIN_PAIRS,
    fit_on: str = "db",
    center: str = "mean",
    exclude: npt.NDArray[np.bool_] | None = None,
) -> dict[str, Any]:
    """Persistent share of ``traversal``'s fix-error variance (see module docstring).

    ``fit_on`` "db": the fixes ``traversal`` won as the map; "query": the fixes of
    ``traversal`` as the query (the paper's literal reading). ``center``: "zero" for a
    zero-mean noise model (the Gaussian's R), "mean" for one that subtracts the mean
    (the GMM). ``exclude`` (n,) leaves rows out like no-fix rows (the wrong places,
    for a model whose noise is that of the right places). Returns ``{"fraction",
    "per_lag", "n_pairs", "lags", "center", "status"}``; the fraction is 0 when fewer
    than ``min_pairs`` lag pairs exist (``"status": "insufficient"``).
    """
    if center not in CENTERS:
        raise ValueError(f"center must be one of {CENTERS}, got {center!r}")
    own = records.db_traversal if fit_on == "db" else records.query_traversal
    ok = (own == traversal) & (records.status == "ok")
    if exclude is not None:
        ok &= ~exclude
    out: dict[str, Any] = {
        "lags": [int(k) for k in lags], "per_lag": {}, "n_pairs": 0, "center": center
    }  # fmt: skip
    if not ok.any():
        return out | {"fraction": 0.0, "status": "insufficient"}
    mu = records.err_ego[ok].mean(axis=0) if center == "mean" else np.zeros(2)
    num = np.zeros(len(lags))
    den = np.zeros(len(lags))
    n_k = np.zeros(len(lags), dtype=np.int64)
    for q in np.unique(records.query_traversal[ok]):
        rows = np.flatnonzero(records.query_traversal == q)  # frame order
        won = ok[rows]
        e = records.err_ego[rows] - mu
        for i, k in enumerate(lags):
            if k >= len(rows):
                continue
            both = won[:-k] & won[k:]
            a, b = e[:-k][both], e[k:][both]
            num[i] += float(np.einsum("ij,ij->", a, b))
            den[i] += 0.5 * float(np.einsum("ij,ij->", a, a) + np.einsum("ij,ij->", b, b))
            n_k[i] += int(both.sum())
    values = []
    for i, k in enumerate(lags):
        if n_k[i] and den[i] > 0:
            out["per_lag"][str(k)] = float(num[i] / den[i])
            values.append(out["per_lag"][str(k)])
    n_total = int(n_k.sum())
    out["n_pairs"] = n_total
    if n_total < min_pairs or not values:
        return out | {"fraction": 0.0, "status": "insufficient"}
    return out | {"fraction": float(np.clip(np.mean(values), 0.0, MAX_FRACTION)), "status": "ok"}
