from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.domain.error_model.base import ErrorModelFormatError
from app.domain.error_model.records import RECORDS_FORMAT_VERSION, ErrorRecords
from app.domain.error_model.synthetic import synthetic_records

TRAVERSALS = {"a": "sunny", "b": "sunny", "c": "night"}


@pytest.fixture
def records(rng: np.random.Generator) -> ErrorRecords:
    return synthetic_records(rng, TRAVERSALS, 50)


def test_from_rows_keeps_no_fix_rows_without_an_error() -> None:
    rows = [
        {"n_kpm": 120, "err_ego": [1.0, -0.5], "db_traversal": "a", "query_traversal": "b",
         "db_condition": "sunny", "query_condition": "night", "status": "ok"},
        {"n_kpm": 3, "err_ego": None, "db_traversal": "a", "query_traversal": "c",
         "db_condition": "sunny", "query_condition": "snow", "status": "no_fix"},
    ]  # fmt: skip
    rec = ErrorRecords.from_rows(rows)
    assert len(rec) == 2
    assert rec.no_fix_rate == 0.5
    assert np.isnan(rec.err_ego[1]).all()
    np.testing.assert_allclose(rec.err_norm[0], np.hypot(1.0, 0.5))


def test_ok_records_need_a_finite_error() -> None:
    with pytest.raises(ValueError, match="finite"):
        ErrorRecords([1], [[np.nan, 0.0]], ["a"], ["b"], ["x"], ["y"], ["ok"])
    with pytest.raises(ValueError, match="status"):
        ErrorRecords([1], [[0.0, 0.0]], ["a"], ["b"], ["x"], ["y"], ["maybe"])


@pytest.mark.parametrize(
    ("role", "kept"),
    [
        ("query", {("a", "b"), ("a", "c"), ("b", "c"), ("c", "b")}),
        ("db", {("b", "a"), ("b", "c"), ("c", "a"), ("c", "b")}),
        ("any", {("b", "c"), ("c", "b")}),
    ],
    ids=["query", "db", "any"],
)
def test_exclude_traversals_by_role(
    records: ErrorRecords, role: str, kept: set[tuple[str, str]]
) -> None:
    # pairs are (db, query); excluding "a" in the given role
    out = records.exclude_traversals(["a"], role=role)
    assert set(zip(out.db_traversal.tolist(), out.query_traversal.tolist(), strict=True)) == kept


def test_filters_by_db_and_query(records: ErrorRecords) -> None:
    assert set(records.for_db("a").db_traversal.tolist()) == {"a"}
    assert set(records.for_query("b", "c").query_traversal.tolist()) == {"b", "c"}
    assert records.only_ok().no_fix_rate == 0.0
    assert records.traversals("query") == ("a", "b", "c")


def test_save_load_round_trip_is_exact(records: ErrorRecords, tmp_path: Path) -> None:
    path = tmp_path / "records.npz"
    records.save(path)
    back = ErrorRecords.load(path)
    np.testing.assert_array_equal(back.n_kpm, records.n_kpm)
    np.testing.assert_array_equal(back.err_ego, records.err_ego)  # NaN rows compare equal
    for name in ("db_traversal", "query_traversal", "db_condition", "query_condition", "status"):
        np.testing.assert_array_equal(getattr(back, name), getattr(records, name))


def test_load_refuses_newer_and_broken_files(records: ErrorRecords, tmp_path: Path) -> None:
    newer = tmp_path / "newer.npz"
    cols = {n: getattr(records, n) for n in ErrorRecords.__dataclass_fields__}
    np.savez(
        newer,
        format=np.array("credloc.error_records"),
        format_version=np.array(RECORDS_FORMAT_VERSION + 1),
        **cols,
    )
    with pytest.raises(ErrorModelFormatError, match="format_version 2 not supported"):
        ErrorRecords.load(newer)

    missing = tmp_path / "missing.npz"
    del cols["status"]
    np.savez(missing, format=np.array("credloc.error_records"), format_version=np.array(1), **cols)
    with pytest.raises(ErrorModelFormatError, match="missing column 'status'"):
        ErrorRecords.load(missing)

    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(ErrorModelFormatError, match="not a readable records file"):
        ErrorRecords.load(garbage)
