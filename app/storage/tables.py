"""The per-traversal image table: one row per map image with its pose and time."""

from __future__ import annotations

import csv
import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray, Pose2
from app.storage.atomic import atomic_write_text

REQUIRED_COLUMNS = ("image_id", "file", "timestamp", "x", "y", "heading", "condition")
OPTIONAL_COLUMNS = ("speed", "yaw_rate")


class TableError(ValueError):
    """A table that cannot be read; the message names the file and row."""


@dataclass(frozen=True)
class TraversalTable:
    """Columnar image table of one traversal (positions in metres in the map frame).

    ``speed`` and ``yaw_rate`` are ground-truth kinematics when the source has them
    (the simulator does), else None.
    """

    name: str
    condition: str
    image_id: npt.NDArray[np.str_]
    file: npt.NDArray[np.str_]
    timestamp: FloatArray
    x: FloatArray
    y: FloatArray
    heading: FloatArray
    speed: FloatArray | None = None
    yaw_rate: FloatArray | None = None

    def __post_init__(self) -> None:
        n = len(self.image_id)
        for col in ("file", "timestamp", "x", "y", "heading"):
            if len(getattr(self, col)) != n:
                raise TableError(f"traversal {self.name!r}: column {col!r} has the wrong length")
        for col in OPTIONAL_COLUMNS:
            val = getattr(self, col)
            if val is not None and len(val) != n:
                raise TableError(f"traversal {self.name!r}: column {col!r} has the wrong length")
        if len(set(self.image_id.tolist())) != n:
            raise TableError(f"traversal {self.name!r}: duplicate image ids")

    def __len__(self) -> int:
        return len(self.image_id)

    @property
    def positions(self) -> FloatArray:
        return np.stack([self.x, self.y], axis=1)

    def pose(self, i: int) -> Pose2:
        return Pose2(float(self.x[i]), float(self.y[i]), float(self.heading[i]))

    def index_of(self, image_id: str) -> int:
        hits = np.flatnonzero(self.image_id == image_id)
        if hits.size == 0:
            raise KeyError(f"traversal {self.name!r} has no image {image_id!r}")
        return int(hits[0])

    def subset(self, idx: npt.NDArray[np.int64]) -> TraversalTable:
        opt = {
            c: (None if getattr(self, c) is None else getattr(self, c)[idx])
            for c in OPTIONAL_COLUMNS
        }
        return TraversalTable(
            self.name, self.condition, self.image_id[idx], self.file[idx], self.timestamp[idx],
            self.x[idx], self.y[idx], self.heading[idx], **opt,
        )  # fmt: skip

    # -- CSV ------------------------------------------------------------------------
    def to_csv_text(self) -> str:
        cols = list(REQUIRED_COLUMNS) + [
            c for c in OPTIONAL_COLUMNS if getattr(self, c) is not None
        ]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        for i in range(len(self)):
            row: list[str] = [str(self.image_id[i]), str(self.file[i])]
            row += [repr(float(getattr(self, c)[i])) for c in ("timestamp", "x", "y", "heading")]
            row.append(self.condition)
            row += [repr(float(getattr(self, c)[i])) for c in cols[len(REQUIRED_COLUMNS) :]]
            w.writerow(row)
        return buf.getvalue()

    def write_csv(self, path: Path) -> None:
        atomic_write_text(path, self.to_csv_text())

    @classmethod
    def read_csv(cls, path: Path, name: str, role_condition: str | None = None) -> TraversalTable:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise TableError(f"{path}: cannot read ({exc.strerror})") from exc
        reader = csv.reader(io.StringIO(text))
        header = next(reader, [])
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise TableError(f"{path}: missing columns {missing}")
        opt = [c for c in OPTIONAL_COLUMNS if c in header]
        rows = [r for r in reader if r]  # as DictReader: blank lines are no rows
        at = {c: header.index(c) for c in list(REQUIRED_COLUMNS) + opt}
        cols = {c: _column(path, rows, c, i) for c, i in at.items()}
        conditions = set(map(str, cols["condition"]))
        if len(conditions) > 1:
            raise TableError(
                f"{path}: one traversal must have one condition, found {sorted(conditions)}"
            )
        condition = conditions.pop() if conditions else (role_condition or "unknown")
        return cls(
            name=name,
            condition=condition,
            image_id=np.asarray(cols["image_id"], dtype=np.str_),
            file=np.asarray(cols["file"], dtype=np.str_),
            **{
                c: np.asarray(cols[c], dtype=np.float64) for c in ("timestamp", "x", "y", "heading")
            },
            **{c: np.asarray(cols[c], dtype=np.float64) for c in opt},
        )


def _column(path: Path, rows: list[list[str]], col: str, i: int) -> list[object] | FloatArray:
    """One column's cells, parsed; checked cell by cell only when the fast path fails.

    A 14k-row table (one traversal of a 127k-image map) parses in ~40 ms instead of
    ~0.5 s of per-cell calls, which is most of a replica's start-up.
    """
    try:
        raw = [r[i] for r in rows]
    except IndexError:
        raw = [r[i] if i < len(r) else None for r in rows]  # type: ignore[misc]
    if col not in ("image_id", "file", "condition") and None not in raw:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # a cell numpy cannot parse: checked below
                vals = np.fromstring(",".join(raw), sep=",")
            if len(vals) == len(raw) and np.isfinite(vals).all():
                return vals
        except (ValueError, DeprecationWarning):
            pass
    elif col in ("image_id", "file", "condition") and all(raw):
        return list(raw)
    return [_parse_cell(path, k + 2, col, v) for k, v in enumerate(raw)]


def _parse_cell(path: Path, lineno: int, col: str, raw: str | None) -> object:
    if raw is None:
        raise TableError(f"{path}, row {lineno}: column {col!r} is empty")
    if col in ("image_id", "file", "condition"):
        if not raw:
            raise TableError(f"{path}, row {lineno}: column {col!r} is empty")
        return raw
    try:
        val = float(raw)
    except ValueError as exc:
        raise TableError(f"{path}, row {lineno}: column {col!r} is not a number: {raw!r}") from exc
    if not math.isfinite(val):
        raise TableError(f"{path}, row {lineno}: column {col!r} is not finite: {raw!r}")
    return val
