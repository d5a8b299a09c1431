"""Cross-validation records: one per (query image, database traversal) pair.

Columnar (numpy arrays) so filtering, binning and fitting stay vectorised. A record
with ``status == "no_fix"`` has no error (``err_ego`` is NaN): it is kept to report a
no-fix rate and never fitted on.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.error_model.base import ErrorModelFormatError
from app.domain.types import FloatArray

RECORDS_FORMAT = "credloc.error_records"
RECORDS_FORMAT_VERSION = 1
STATUS_VALUES = ("ok", "no_fix")
_TEXT_COLUMNS = ("db_traversal", "query_traversal", "db_condition", "query_condition", "status")


@dataclass(frozen=True, slots=True, eq=False)
class ErrorRecords:
    """N cross-validation records.

    Attributes
    ----------
    n_kpm : (N,) int, verified keypoint inliers of the winning match
    err_ego : (N, 2) predicted - true position in the query's ego frame (m);
        NaN rows for no-fix records
    db_traversal, query_traversal : (N,) str
    db_condition, query_condition : (N,) str (e.g. sunny / night / snow / day)
    status : (N,) "ok" | "no_fix"
    """

    n_kpm: npt.NDArray[np.int64]
    err_ego: FloatArray
    db_traversal: npt.NDArray[np.str_]
    query_traversal: npt.NDArray[np.str_]
    db_condition: npt.NDArray[np.str_]
    query_condition: npt.NDArray[np.str_]
    status: npt.NDArray[np.str_]

    def __post_init__(self) -> None:
        n_kpm = np.asarray(self.n_kpm, dtype=np.int64).reshape(-1)
        n = n_kpm.shape[0]
        err = np.asarray(self.err_ego, dtype=np.float64).reshape(n, 2)
        object.__setattr__(self, "n_kpm", n_kpm)
        object.__setattr__(self, "err_ego", err)
        for name in _TEXT_COLUMNS:
            col = np.asarray(getattr(self, name), dtype=np.str_).reshape(-1)
            if col.shape[0] != n:
                raise ValueError(f"{name} has {col.shape[0]} rows, n_kpm has {n}")
            object.__setattr__(self, name, col)
        bad = ~np.isin(self.status, STATUS_VALUES)
        if bad.any():
            raise ValueError(f"status must be one of {STATUS_VALUES}, got {self.status[bad][0]!r}")
        if not np.all(np.isfinite(err[self.status == "ok"])):
            raise ValueError("records with status 'ok' must have a finite err_ego")

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_rows(cls, rows: Iterable[Mapping[str, Any]]) -> ErrorRecords:
        """Build from dicts with the column names as keys (``err_ego`` may be None)."""
        rows = list(rows)
        nan2 = [np.nan, np.nan]
        return cls(
            n_kpm=np.array([int(r["n_kpm"]) for r in rows], dtype=np.int64),
            err_ego=np.array(
                [nan2 if r.get("err_ego") is None else r["err_ego"] for r in rows], dtype=float
            ).reshape(-1, 2),
            **{
                name: np.array([str(r[name]) for r in rows], dtype=np.str_)
                for name in _TEXT_COLUMNS
            },
        )

    @classmethod
    def concat(cls, parts: Sequence[ErrorRecords]) -> ErrorRecords:
        """Rows of all ``parts`` in order."""
        if not parts:
            raise ValueError("nothing to concatenate")
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )

    # ------------------------------------------------------------------ views

    def __len__(self) -> int:
        return int(self.n_kpm.shape[0])

    @property
    def ok(self) -> npt.NDArray[np.bool_]:
        """(N,) mask of records with a fix."""
        return np.asarray(self.status == "ok")

    @property
    def err_norm(self) -> FloatArray:
        """(N,) ||err_ego|| (NaN for no-fix records)."""
        return np.hypot(self.err_ego[:, 0], self.err_ego[:, 1])

    @property
    def no_fix_rate(self) -> float:
        """Fraction of records without a fix (NaN when empty)."""
        return float(np.mean(~self.ok)) if len(self) else float("nan")

    def traversals(self, role: str = "db") -> tuple[str, ...]:
        """Sorted unique traversal names in the ``db`` or ``query`` column."""
        return tuple(sorted(set(self._column(role).tolist())))

    def _column(self, role: str) -> npt.NDArray[np.str_]:
        if role == "db":
            return self.db_traversal
        if role == "query":
            return self.query_traversal
        raise ValueError(f"role must be 'db' or 'query', got {role!r}")

    # ------------------------------------------------------------------ filtering

    def select(self, mask: npt.ArrayLike) -> ErrorRecords:
        """Rows where ``mask`` (bool (N,) or integer indices) holds."""
        idx = np.asarray(mask)
        return ErrorRecords(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def only_ok(self) -> ErrorRecords:
        return self.select(self.ok)

    def for_db(self, *names: str) -> ErrorRecords:
        """Records whose database traversal is one of ``names``."""
        return self.select(np.isin(self.db_traversal, names))

    def for_query(self, *names: str) -> ErrorRecords:
        """Records whose query traversal is one of ``names``."""
        return self.select(np.isin(self.query_traversal, names))

    def exclude_traversals(self, names: Iterable[str], role: str = "any") -> ErrorRecords:
        """Drop records that involve ``names`` as ``"db"``, ``"query"`` or ``"any"`` side.

        Leave-one-out with held-out traversal l: ``role="query"`` keeps l's records as a
        database (other queries against l), ``role="any"`` removes l entirely.
        """
        names = list(names)
        if role == "any":
            hit = np.isin(self.db_traversal, names) | np.isin(self.query_traversal, names)
        else:
            hit = np.isin(self._column(role), names)
        return self.select(~hit)

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | Path) -> None:
        """Write a compressed ``.npz`` (no pickles; string columns as unicode arrays)."""
        cols = {f.name: getattr(self, f.name) for f in fields(self)}
        with open(Path(path), "wb") as fh:
            np.savez_compressed(
                fh,
                format=np.array(RECORDS_FORMAT),
                format_version=np.array(RECORDS_FORMAT_VERSION),
                **cols,
            )

    @classmethod
    def load(cls, path: str | Path) -> ErrorRecords:
        """Read a file written by :meth:`save`.

        Raises
        ------
        ErrorModelFormatError
            not a records file, a newer format version, missing or inconsistent columns
        """
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise ErrorModelFormatError(f"{path}: not a readable records file ({exc})") from exc
        if str(data.get("format", "")) != RECORDS_FORMAT:
            raise ErrorModelFormatError(f"{path}: not a {RECORDS_FORMAT} file")
        version = int(data.get("format_version", -1))
        if version > RECORDS_FORMAT_VERSION or version < 1:
            raise ErrorModelFormatError(
                f"{path}: records format_version {version} not supported "
                f"(this code reads 1..{RECORDS_FORMAT_VERSION})"
            )
        try:
            return cls(**{f.name: data[f.name] for f in fields(cls)})
        except KeyError as exc:
            raise ErrorModelFormatError(f"{path}: missing column {exc.args[0]!r}") from exc
        except ValueError as exc:
            raise ErrorModelFormatError(f"{path}: {exc}") from exc
