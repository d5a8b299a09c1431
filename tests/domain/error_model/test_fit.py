from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.calibration.metrics import expected_calibration_error
from app.domain.error_model.base import POOLED
from app.domain.error_model.binning import BinningConfig
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.fit import (
    effective_count,
    fit_error_models,
    pair_correlation,
    shrunk_cell,
)
from app.domain.error_model.groups import CROSS_CONDITION, SAME_CONDITION, group_of
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.synthetic import synthetic_records
from app.domain.error_model.traversal import TraversalErrorModel

GAUSSIAN_ONLY = ErrorModelConfig(gmm=None)
THREE = {"day_left": "day", "day_right": "day", "night_right": "night"}


@pytest.fixture(scope="module")
def records() -> ErrorRecords:
    return synthetic_records(np.random.default_rng(0), THREE, 300)


def two_scale_records(rng: np.random.Generator, n_same: int, n_cross: int) -> ErrorRecords:
    """Database "a": same-condition pairs with 1 m errors, cross-condition with 4 m, and
    the same n_kpm distribution for both, so n_kpm bins cannot tell them apart."""
    n = n_same + n_cross
    cross = np.arange(n) >= n_same
    err = rng.normal(size=(n, 2)) * np.where(cross, 4.0, 1.0)[:, None]
    return ErrorRecords(
        n_kpm=rng.integers(50, 500, n),
        err_ego=err,
        db_traversal=np.full(n, "a"),
        query_traversal=np.where(cross, "night_q", "day_q"),
        db_condition=np.full(n, "day"),
        query_condition=np.where(cross, "night", "day"),
        status=np.full(n, "ok"),
    )


def test_one_model_per_database_traversal(records: ErrorRecords) -> None:
    models = fit_error_models(records, GAUSSIAN_ONLY, fitted_at="2025-01-01T00:00:00Z")
    assert set(models) == set(THREE)
    m = models["night_right"]
    assert isinstance(m, TraversalErrorModel) and m.fitted_at == "2025-01-01T00:00:00Z"
    mine = records.for_db("night_right")
    assert m.data["n_records"] == len(mine)
    assert m.data["n_no_fix"] == int((~mine.ok).sum())
    assert m.data["partner_role"] == "query_traversal"
    assert set(m.data["per_partner"]) == {"day_left", "day_right"}
    assert sum(m.data["per_bin"]) == int(mine.ok.sum()) == m.data["n_fix"]
    assert m.condition == "night"
    assert m.gmm is None


def test_the_papers_literal_reading_fits_on_query_records(records: ErrorRecords) -> None:
    models = fit_error_models(records, ErrorModelConfig(gmm=None, fit_on="query", grouping=None))
    m = models["day_left"]
    assert m.data["partner_role"] == "db_traversal"
    assert set(m.data["per_partner"]) == {"day_right", "night_right"}
    assert m.data["n_records"] == len(records.for_query("day_left"))
    assert m.gaussian.cells.keys() == {POOLED}


def test_no_fix_records_are_counted_not_fitted(records: ErrorRecords) -> None:
    assert (~records.ok).any()
    models = fit_error_models(records, GAUSSIAN_ONLY)
    total = sum(c.n_samples for m in models.values() for c in m.gaussian.cells[POOLED])
    assert total == int(records.ok.sum())


def test_grouped_model_beats_pooled_when_pair_kinds_differ(rng: np.random.Generator) -> None:
    # the database's records are mostly cross-condition; the queries it serves are not
    # (1,350 same-condition records: the grouped ECE's sampling noise is then ~AUDIT;
    # with 450 it was 0.022 +- 0.010 over 20 seeds, 1.8 standard deviations under 0.04)
    train = two_scale_records(rng, n_same=1350, n_cross=7650)
    test = two_scale_records(rng, n_same=2000, n_cross=0)
    cfg = ErrorModelConfig(gmm=None, binning=BinningConfig(n_bins=3, min_count=100))
    pooled = fit_error_models(train, ErrorModelConfig(gmm=None, grouping=None, binning=cfg.binning))
    grouped = fit_error_models(train, cfg)
    ece_pooled = expected_calibration_error(score_records(pooled, test))
    ece_grouped = expected_calibration_error(score_records(grouped, test))
    assert ece_pooled > 0.15, "pooling serves same-condition queries the cross-condition scale"
    assert ece_grouped < 0.04  # sampling noise of ~450 same-condition records per bin
    assert ece_grouped < ece_pooled / 4


@pytest.mark.parametrize("held_out", sorted(THREE), ids=sorted(THREE))
def test_leave_one_out_generalises_with_pair_kind_groups(
    records: ErrorRecords, held_out: str
) -> None:
    # three traversals: the models serving the held-out queries saw other pair kinds
    train = records.exclude_traversals([held_out], role="query")
    test = records.for_query(held_out)
    pooled = fit_error_models(train, ErrorModelConfig(gmm=None, grouping=None))
    grouped = fit_error_models(train, GAUSSIAN_ONLY)
    ece_pooled = expected_calibration_error(score_records(pooled, test))
    ece_grouped = expected_calibration_error(score_records(grouped, test))
    assert ece_grouped < ece_pooled
    assert ece_grouped < 0.08


def test_a_cell_without_own_records_borrows_across_traversals(records: ErrorRecords) -> None:
    # without day_left's queries, day_right has no same-condition pairs of its own
    train = records.exclude_traversals(["day_left"], role="query")
    m = fit_error_models(train, GAUSSIAN_ONLY)["day_right"]
    same = m.predict(200, 0.0, group=SAME_CONDITION).provenance
    assert same.group_used == SAME_CONDITION
    assert same.n_samples == 0 and same.shrinkage == 0.0 and same.n_effective > 20
    cross = m.predict(200, 0.0, group=CROSS_CONDITION).provenance
    assert cross.n_samples > 0 and 0.0 < cross.shrinkage < 1.0


@pytest.mark.parametrize("group", [None, "no-such-group"], ids=["none", "unknown"])
def test_missing_or_unknown_group_falls_back_to_pooled(
    records: ErrorRecords, group: str | None
) -> None:
    m = fit_error_models(records, GAUSSIAN_ONLY)["day_left"]
    u = m.predict(150, 0.0, group=group)
    assert u.provenance.group_used == POOLED and u.provenance.group_requested == group
    assert u.provenance.shrinkage == 1.0


def test_traversal_model_derives_the_group_from_the_query_condition(records: ErrorRecords) -> None:
    m = fit_error_models(records, GAUSSIAN_ONLY)["night_right"]
    assert m.group_for("night") == SAME_CONDITION
    assert m.group_for("day") == CROSS_CONDITION
    assert m.group_for(None) is None


def test_group_labels_at_query_time() -> None:
    assert group_of("pair_kind", "day", "day") == SAME_CONDITION
    assert group_of("pair_kind", "day", "night") == CROSS_CONDITION
    assert group_of("pair_kind", "day", None) is None
    assert group_of("pair_kind", "day", "unknown") is None
    assert group_of("query_condition", None, "snow") == "snow"
    assert group_of("condition_pair", "day", "snow") == "snow->day"
    assert group_of(None, "day", "snow") is None


def test_shrinkage_weights() -> None:
    own, group, pooled = np.zeros((30, 2)), np.ones((200, 2)), np.full((100, 2), 2.0)
    cell = shrunk_cell(own, group, pooled, kappa=30.0)
    lam_o, lam_g = 30 / 60, 200 / 230
    assert cell.shrinkage == pytest.approx(lam_o)
    np.testing.assert_allclose(cell.weights[:30].sum(), lam_o)
    np.testing.assert_allclose(cell.weights[30:230].sum(), (1 - lam_o) * lam_g)
    np.testing.assert_allclose(cell.weights[230:].sum(), (1 - lam_o) * (1 - lam_g))
    assert shrunk_cell(own, group, pooled, kappa=0.0).weights[:30].sum() == pytest.approx(1.0)


def test_shrinkage_takes_an_effective_own_count() -> None:
    own, group, pooled = np.zeros((30, 2)), np.ones((200, 2)), np.full((100, 2), 2.0)
    cell = shrunk_cell(own, group, pooled, kappa=30.0, n_own=3.0)
    assert cell.shrinkage == pytest.approx(3 / 33)
    np.testing.assert_allclose(cell.weights[30:230].sum(), (1 - 3 / 33) * 200 / 230)


def test_effective_count_is_the_design_effect_per_pair() -> None:
    pairs = np.array(["a"] * 10 + ["b"] * 5 + ["c"])
    assert effective_count(pairs, 0.0) == 16.0
    assert effective_count(pairs, 1.0) == pytest.approx(3.0)  # one per pair
    assert effective_count(pairs, 0.25) == pytest.approx(10 / 3.25 + 5 / 2.0 + 1.0)
    assert effective_count(pairs[:0], 0.5) == 0.0


def clustered_records(
    rng: np.random.Generator, n_pairs: int, per_pair: int, between: float, within: float
) -> ErrorRecords:
    """Each (query, database) pair adds its own offset ~ N(0, between) to N(0, within)."""
    offsets = rng.normal(size=(n_pairs, 2)) * np.sqrt(between)
    err = np.repeat(offsets, per_pair, axis=0) + rng.normal(size=(n_pairs * per_pair, 2)) * np.sqrt(
        within
    )
    n = n_pairs * per_pair
    return ErrorRecords(
        n_kpm=rng.integers(50, 500, n),
        err_ego=err,
        db_traversal=np.repeat([f"db{i % 3}" for i in range(n_pairs)], per_pair),
        query_traversal=np.repeat([f"q{i}" for i in range(n_pairs)], per_pair),
        db_condition=np.full(n, "day"),
        query_condition=np.full(n, "day"),
        status=np.full(n, "ok"),
    )


@pytest.mark.parametrize("between", [0.0, 1.0, 3.0])
def test_pair_correlation_recovers_the_between_pair_share(between: float) -> None:
    rec = clustered_records(np.random.default_rng(4), 60, 200, between, 1.0)
    assert pair_correlation(rec) == pytest.approx(between / (between + 1.0), abs=0.08)


def test_pair_correlation_needs_two_pairs_with_enough_fixes() -> None:
    rec = clustered_records(np.random.default_rng(5), 2, 200, 1.0, 1.0)
    assert pair_correlation(rec.select(rec.query_traversal == "q0")) == 0.0
    assert pair_correlation(rec, min_records=500) == 0.0


def test_a_few_records_of_one_odd_pair_do_not_dominate_a_cell(rng: np.random.Generator) -> None:
    # database "a" has 1 m same-condition errors from many pairs across traversals, and
    # 20 records of one pair that sit 5 m off: with records counted one by one they are
    # 2/3 of a's cell; counted as what they are (one pair) they are a small share
    n = 4000
    pair = rng.integers(0, 20, n)
    err = rng.normal(size=(n, 2)) + rng.normal(size=(20, 2))[pair]
    odd = np.zeros((20, 2)) + [0.0, 5.0]
    rec = ErrorRecords(
        n_kpm=np.full(n + 20, 300),
        err_ego=np.vstack([err, odd + rng.normal(size=(20, 2)) * 0.2]),
        db_traversal=np.concatenate([np.array([f"b{p % 4}" for p in pair]), np.full(20, "a")]),
        query_traversal=np.concatenate([np.array([f"q{p}" for p in pair]), np.full(20, "odd")]),
        db_condition=np.full(n + 20, "day"),
        query_condition=np.full(n + 20, "day"),
        status=np.full(n + 20, "ok"),
    )
    share, radius = {}, {}
    for rho in (0.0, None):
        cfg = replace(GAUSSIAN_ONLY, pair_correlation=rho)
        model = fit_error_models(rec, cfg, traversals=["a"])["a"]
        u = model.predict(300, 0.0, group=SAME_CONDITION, levels=[0.5])
        share[rho], radius[rho] = u.provenance.shrinkage, float(u.bounds[0])
    assert model.config.pair_correlation is not None and model.config.pair_correlation > 0.1
    assert share[0.0] == pytest.approx(20 / 30)
    assert 0.05 < share[None] < share[0.0] / 2
    # the median bound follows the many pairs (~1.5 m), not the odd one (5 m)
    assert radius[None] < 3.0 < radius[0.0]


def test_fitting_a_traversal_without_fixes_fails_clearly(records: ErrorRecords) -> None:
    with pytest.raises(ValueError, match="no records with a fix for traversal 'elsewhere'"):
        fit_error_models(records, GAUSSIAN_ONLY, traversals=["elsewhere"])


def test_persistence_is_per_model_kind_and_old_files_share_one(records: ErrorRecords) -> None:
    model = fit_error_models(records, ErrorModelConfig())["night_right"]
    stored = model.data["persistence"]
    assert stored["gaussian"]["center"] == "zero" and stored["gmm"]["center"] == "mean"
    for kind in ("gaussian", "gmm"):
        u = model.predict(150, 0.3, kind=kind)
        assert u.persistent_fraction == pytest.approx(stored[kind]["fraction"])
    old = TraversalErrorModel.from_dict(
        model.to_dict() | {"data": {**model.data, "persistence": {"fraction": 0.4}}}
    )
    assert old.persistence("gaussian") == old.persistence("gmm") == 0.4
