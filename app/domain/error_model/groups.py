"""Group covariates: what besides (traversal, n_kpm) an error model is conditioned on.

A *grouping* maps a record's (database condition, query condition) to a group label.
Fitting (``fit.py``) derives labels from the records' true conditions; at query time
the caller passes the label of the *estimated* query condition (``group_of``), and
None when it has no estimate: the model then answers from its pooled cells.

- ``pair_kind``: ``same_condition`` / ``cross_condition``. Coarse, so every label has
  data even with few traversals (e.g. a day query against a night database is
  "cross" wherever it was seen), which is what leave-one-out over a handful of
  traversals needs.
- ``query_condition``: the query's condition itself.
- ``condition_pair``: ``"<query>-><db>"``, the finest; needs many traversals.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.domain.error_model.records import ErrorRecords

GROUPINGS = ("pair_kind", "query_condition", "condition_pair")
SAME_CONDITION = "same_condition"
CROSS_CONDITION = "cross_condition"
# conditions that mean "no estimate": the query falls back to the pooled model
UNKNOWN_CONDITIONS = frozenset({"", "unknown", "none", "null"})


def check_grouping(grouping: str | None) -> None:
    if grouping is not None and grouping not in GROUPINGS:
        raise ValueError(f"grouping must be None or one of {GROUPINGS}, got {grouping!r}")


def group_of(
    grouping: str | None, db_condition: str | None, query_condition: str | None
) -> str | None:
    """Group label of one pair, or None (-> pooled) when grouping is off or a condition unknown."""
    check_grouping(grouping)
    if grouping is None or _unknown(query_condition):
        return None
    assert query_condition is not None
    if grouping == "query_condition":
        return query_condition
    if _unknown(db_condition):
        return None
    if grouping == "pair_kind":
        return SAME_CONDITION if query_condition == db_condition else CROSS_CONDITION
    return f"{query_condition}->{db_condition}"


def _unknown(condition: str | None) -> bool:
    return condition is None or condition.strip().lower() in UNKNOWN_CONDITIONS


def group_labels(records: ErrorRecords, grouping: str | None) -> npt.NDArray[np.str_]:
    """Group label (N,) of every record; "" for all when grouping is None."""
    check_grouping(grouping)
    if grouping is None:
        return np.full(len(records), "", dtype=np.str_)
    q, db = records.query_condition, records.db_condition
    if grouping == "query_condition":
        return q.copy()
    if grouping == "pair_kind":
        return np.where(q == db, SAME_CONDITION, CROSS_CONDITION).astype(np.str_)
    return np.char.add(np.char.add(q, "->"), db)
