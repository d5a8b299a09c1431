"""The persistent share of a traversal's fix error, from frame-ordered records."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.persistence import persistent_fraction
from app.domain.error_model.records import ErrorRecords


def records_with(rng, rho: float, n_queries: int = 6, n: int = 400) -> ErrorRecords:
    """Per query traversal a constant offset (variance rho) plus white noise (1 - rho),
    won by "m" except a few no-fix frames and frames won by "other"."""
    errs, db, q, status = [], [], [], []
    for k in range(n_queries):
        offset = rng.normal(0, np.sqrt(rho), 2)
        e = offset + rng.normal(0, np.sqrt(1 - rho), (n, 2))
        who = np.where(rng.random(n) < 0.1, "other", "m")
        st = np.where(rng.random(n) < 0.05, "no_fix", "ok")
        e[st == "no_fix"] = np.nan
        errs.append(e), db.append(who), q.append(np.full(n, f"q{k}")), status.append(st)
    n_all = n_queries * n
    return ErrorRecords(
        n_kpm=np.full(n_all, 100), err_ego=np.concatenate(errs),
        db_traversal=np.concatenate(db), query_traversal=np.concatenate(q),
        db_condition=np.full(n_all, "sunny"), query_condition=np.full(n_all, "sunny"),
        status=np.concatenate(status),
    )  # fmt: skip


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.8])
def test_recovers_the_offset_share(rng, rho: float) -> None:
    # 6 offsets are few draws: the estimate follows their sample variance, so allow
    # for it rather than for the nominal rho alone
    got = persistent_fraction(records_with(rng, rho, n_queries=40), "m")
    assert got["status"] == "ok" and got["n_pairs"] > 1000
    assert abs(got["fraction"] - rho) < 0.12
    assert set(got["per_lag"]) == {"1", "2", "5", "10"}


def test_white_noise_only_is_near_zero_and_never_negative(rng) -> None:
    got = persistent_fraction(records_with(rng, 0.0), "m")
    assert 0.0 <= got["fraction"] < 0.05


def test_too_few_pairs_is_insufficient(rng) -> None:
    recs = records_with(rng, 0.8, n_queries=1, n=20)
    got = persistent_fraction(recs, "m", min_pairs=500)
    assert got == got | {"fraction": 0.0, "status": "insufficient"}
    assert persistent_fraction(recs, "nobody")["status"] == "insufficient"


def test_the_query_reading_uses_the_query_column(rng) -> None:
    # the paper's reading: "m" is the query, matched against blocks of other traversals
    # (one offset each); the estimator must read the query column
    r = records_with(rng, 0.8, n_queries=40)
    swapped = ErrorRecords(r.n_kpm, r.err_ego, r.query_traversal, r.db_traversal,
                           r.query_condition, r.db_condition, r.status)  # fmt: skip
    got = persistent_fraction(swapped, "m", fit_on="query")
    assert got["status"] == "ok" and abs(got["fraction"] - 0.8) < 0.12
    assert persistent_fraction(swapped, "m")["status"] == "insufficient"  # no db "m"


def test_a_shared_mean_offset_persists_about_zero_not_about_the_mean(rng) -> None:
    # every query traversal has the same offset (1, 0.5): white about the mean, but a
    # zero-mean noise model (the Gaussian's R) holds it and must call it persistent
    r = records_with(rng, 0.0, n_queries=10)
    shifted = ErrorRecords(r.n_kpm, r.err_ego + np.array([1.0, 0.5]), r.db_traversal,
                           r.query_traversal, r.db_condition, r.query_condition, r.status)  # fmt: skip
    about_mean = persistent_fraction(shifted, "m", center="mean")
    about_zero = persistent_fraction(shifted, "m", center="zero")
    assert about_mean["center"] == "mean" and about_mean["fraction"] < 0.05
    share = 1.25 / (1.25 + 2.0)  # offset |mu|^2 over |mu|^2 + white variance (2 x 1)
    assert about_zero["center"] == "zero" and abs(about_zero["fraction"] - share) < 0.05


def test_unknown_center_is_refused(rng) -> None:
    with pytest.raises(ValueError, match="center"):
        persistent_fraction(records_with(rng, 0.5), "m", center="median")
