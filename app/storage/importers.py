"""Importers: turn folders of images with positions into map bundles.

Two layouts are understood:

* **generic CSV** (``credloc import csv SRC BUNDLE``): every sub-folder of SRC that holds
  a ``poses.csv`` is a traversal named after the folder. Columns: ``image`` (file name
  inside the folder), either ``x, y`` (metres, map frame) or ``lat, lon`` (WGS84
  degrees, converted to local east/north metres around ``--origin`` or the first
  point), and optionally ``heading`` (rad, CCW from east; derived from the track when
  absent), ``timestamp`` (s; derived from the track at a nominal speed when absent),
  ``condition`` (else ``--condition``, else ``unknown``), ``image_id`` (else the file
  stem), and ``speed`` (m/s) / ``yaw_rate`` (rad/s) as ground-truth kinematics (kept in
  the traversal's table when given; a column given must be filled on every row).
* **Gardens Point** (``credloc import gardens-point SRC BUNDLE``): SRC holds
  ``poses.csv`` with ``traversal,image,place_id,x_m,y_m,heading_rad,condition``.

Bad input raises :class:`ImportErrorDetail` naming the file and row.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from app.domain.geo import geodetic_to_enu, track_distance, track_headings
from app.storage.bundle import MapBundle
from app.storage.tables import TraversalTable

GARDENS_POINT_COLUMNS = ("traversal", "image", "place_id", "x_m", "y_m", "heading_rad", "condition")
WALKING_SPEED_MPS = 1.4


class ImportErrorDetail(ValueError):
    """Import input that cannot be used; the message names the file and row."""


@dataclass(frozen=True, slots=True)
class _Row:
    lineno: int
    image: str
    image_id: str
    a: float  # x or lat
    b: float  # y or lon
    heading: float | None
    timestamp: float | None
    condition: str | None
    speed: float | None = None
    yaw_rate: float | None = None


KINEMATICS_COLUMNS = ("speed", "yaw_rate")


def _read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            return list(reader.fieldnames or []), rows
    except OSError as exc:
        raise ImportErrorDetail(f"{path}: cannot read ({exc.strerror})") from exc
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ImportErrorDetail(f"{path}: not a readable CSV ({exc})") from exc


def _number(
    path: Path, lineno: int, col: str, raw: str | None, optional: bool = False
) -> float | None:
    if raw is None or raw.strip() == "":
        if optional:
            return None
        raise ImportErrorDetail(f"{path}, row {lineno}: column {col!r} is empty")
    try:
        val = float(raw)
    except ValueError as exc:
        raise ImportErrorDetail(
            f"{path}, row {lineno}: column {col!r} is not a number: {raw!r}"
        ) from exc
    if not math.isfinite(val):
        raise ImportErrorDetail(f"{path}, row {lineno}: column {col!r} is not finite ({raw!r})")
    return val


def _check_image(path: Path, where: str) -> bytes:
    if not path.is_file():
        raise ImportErrorDetail(f"{where}: unknown image {path.name!r} (no such file {path})")
    data = path.read_bytes()
    img = (
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_4)
        if data
        else None
    )
    if img is None or img.size == 0:
        raise ImportErrorDetail(f"{where}: image {path.name!r} cannot be decoded")
    return data


def _parse_generic(path: Path) -> tuple[list[_Row], bool]:
    header, raw_rows = _read_rows(path)
    geodetic = {"lat", "lon"} <= set(header)
    needed = ["image"] + (["lat", "lon"] if geodetic else ["x", "y"])
    missing = [c for c in needed if c not in header]
    if missing:
        hint = " (positions need x,y in metres or lat,lon in degrees)" if "image" in header else ""
        raise ImportErrorDetail(f"{path}: missing columns {missing}{hint}")
    kinematics = [c for c in KINEMATICS_COLUMNS if c in header]
    rows: list[_Row] = []
    for lineno, r in enumerate(raw_rows, start=2):
        kin = {c: _number(path, lineno, c, r.get(c)) for c in kinematics}
        image = (r.get("image") or "").strip()
        if not image:
            raise ImportErrorDetail(f"{path}, row {lineno}: column 'image' is empty")
        a = _number(path, lineno, needed[1], r.get(needed[1]))
        b = _number(path, lineno, needed[2], r.get(needed[2]))
        rows.append(
            _Row(
                lineno=lineno,
                image=image,
                image_id=(r.get("image_id") or "").strip() or Path(image).stem,
                a=float(a),  # type: ignore[arg-type]
                b=float(b),  # type: ignore[arg-type]
                heading=_number(path, lineno, "heading", r.get("heading"), optional=True),
                timestamp=_number(path, lineno, "timestamp", r.get("timestamp"), optional=True),
                condition=(r.get("condition") or "").strip() or None,
                **kin,
            )
        )
    if not rows:
        raise ImportErrorDetail(f"{path}: no rows")
    return rows, geodetic


def _check_unique(path: Path, rows: Sequence[_Row]) -> None:
    seen: dict[str, int] = {}
    for r in rows:
        if r.image_id in seen:
            raise ImportErrorDetail(
                f"{path}, row {r.lineno}: duplicate image id {r.image_id!r} (first at row {seen[r.image_id]})"
            )
        seen[r.image_id] = r.lineno


def _fill_track(
    xy: np.ndarray, rows: Sequence[_Row], nominal_speed: float
) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    headings = [r.heading for r in rows]
    times = [r.timestamp for r in rows]
    derived_heading = any(h is None for h in headings)
    derived_time = any(t is None for t in times)
    heading = track_headings(xy) if derived_heading else np.asarray(headings, dtype=np.float64)
    if derived_time:
        timestamp = track_distance(xy) / nominal_speed
    else:
        timestamp = np.asarray(times, dtype=np.float64)
    return heading, timestamp, derived_heading, derived_time


def _check_time_order(path: Path, rows: Sequence[_Row], timestamp: np.ndarray) -> None:
    back = np.flatnonzero(np.diff(timestamp) < 0)
    if back.size:
        r = rows[int(back[0]) + 1]
        raise ImportErrorDetail(f"{path}, row {r.lineno}: timestamp goes backwards")


def _images(folder: Path, rows: Sequence[_Row], csv_path: Path) -> list[tuple[str, bytes]]:
    return [(r.image, _check_image(folder / r.image, f"{csv_path}, row {r.lineno}")) for r in rows]


def import_csv(
    src: str | Path,
    out: str | Path,
    *,
    origin: tuple[float, float, float] | None = None,
    condition: str | None = None,
    query_traversals: Sequence[str] = (),
    nominal_speed: float = 1.0,
    overwrite: bool = False,
) -> MapBundle:
    """Import the generic layout (see module docstring) into a new bundle at ``out``."""
    src = Path(src)
    folders = sorted(p.parent for p in src.glob("*/poses.csv"))
    if not folders:
        raise ImportErrorDetail(f"{src}: no traversal folders with a poses.csv")
    unknown = set(query_traversals) - {f.name for f in folders}
    if unknown:
        raise ImportErrorDetail(f"{src}: --queries names unknown traversals {sorted(unknown)}")
    parsed = [(f, *_parse_generic(f / "poses.csv")) for f in folders]
    geo_origin = origin
    if any(g for _, _, g in parsed) and geo_origin is None:
        first = parsed[0][1][0]
        geo_origin = (first.a, first.b, 0.0)
    bundle = MapBundle.create(
        out,
        name=Path(out).name,
        source={"kind": "csv", "path": str(src.resolve()), "nominal_speed_mps": nominal_speed},
        geodetic_origin=None
        if geo_origin is None
        else {"lat": geo_origin[0], "lon": geo_origin[1], "alt": geo_origin[2]},
        overwrite=overwrite,
    )
    for folder, rows, geodetic in parsed:
        table, images = _traversal(folder, folder.name, rows, geodetic, geo_origin, condition,
                                   nominal_speed)  # fmt: skip
        role = "query" if folder.name in query_traversals else "database"
        bundle.add_traversal(table, images, role=role)
    return bundle


def read_traversal(
    folder: str | Path,
    name: str | None = None,
    *,
    origin: dict[str, float] | None = None,
    condition: str | None = None,
    nominal_speed: float = 1.0,
) -> tuple[TraversalTable, list[tuple[str, bytes]]]:
    """One traversal folder of the CSV layout (its images and a ``poses.csv``), read and
    checked as ``import csv`` reads each of its sub-folders: (table, [(file, bytes)]).

    ``origin`` is the map's geodetic origin (lat, lon, alt): needed when the CSV gives
    lat/lon, so the traversal lands in the map's local frame.
    """
    folder = Path(folder)
    csv_path = folder / "poses.csv"
    if not csv_path.is_file():
        raise ImportErrorDetail(
            f"{folder}: no poses.csv (a traversal folder holds its images and poses.csv)"
        )
    rows, geodetic = _parse_generic(csv_path)
    geo = None if origin is None else (origin["lat"], origin["lon"], origin.get("alt", 0.0))
    if geodetic and geo is None:
        raise ImportErrorDetail(f"{csv_path}: lat/lon positions but the map has no geodetic origin")
    return _traversal(folder, name or folder.name, rows, geodetic, geo, condition, nominal_speed)


def _traversal(
    folder: Path,
    name: str,
    rows: list[_Row],
    geodetic: bool,
    geo_origin: tuple[float, float, float] | None,
    condition: str | None,
    nominal_speed: float,
) -> tuple[TraversalTable, list[tuple[str, bytes]]]:
    csv_path = folder / "poses.csv"
    _check_unique(csv_path, rows)
    ab = np.array([[r.a, r.b] for r in rows])
    xy = geodetic_to_enu(ab[:, 0], ab[:, 1], geo_origin) if geodetic else ab  # type: ignore[arg-type]
    heading, timestamp, _, _ = _fill_track(xy, rows, nominal_speed)
    _check_time_order(csv_path, rows, timestamp)
    conds = {r.condition or condition or "unknown" for r in rows}
    if len(conds) > 1:
        raise ImportErrorDetail(
            f"{csv_path}: one traversal must have one condition, found {sorted(conds)}"
        )
    table = TraversalTable(
        name=name,
        condition=conds.pop(),
        image_id=np.array([r.image_id for r in rows], dtype=np.str_),
        file=np.array([r.image for r in rows], dtype=np.str_),
        timestamp=timestamp,
        x=xy[:, 0].copy(),
        y=xy[:, 1].copy(),
        heading=heading,
        **{
            c: np.array([getattr(r, c) for r in rows], dtype=np.float64)
            for c in KINEMATICS_COLUMNS
            if getattr(rows[0], c) is not None
        },
    )
    return table, _images(folder, rows, csv_path)


def _gardens_rows(path: Path) -> dict[str, list[tuple[int, dict[str, str]]]]:
    header, raw = _read_rows(path)
    missing = [c for c in GARDENS_POINT_COLUMNS if c not in header]
    if missing:
        raise ImportErrorDetail(f"{path}: missing columns {missing}")
    by_trav: dict[str, list[tuple[int, dict[str, str]]]] = {}
    for lineno, r in enumerate(raw, start=2):
        by_trav.setdefault(r["traversal"], []).append((lineno, r))
    if not by_trav:
        raise ImportErrorDetail(f"{path}: no rows")
    return by_trav


def _gardens_traversal(src: Path, path: Path, name: str, rows: list[tuple[int, dict[str, str]]]):
    parsed = [
        _Row(
            lineno=ln,
            image=r["image"],
            image_id=Path(r["image"]).stem,
            a=float(_number(path, ln, "x_m", r["x_m"])),  # type: ignore[arg-type]
            b=float(_number(path, ln, "y_m", r["y_m"])),  # type: ignore[arg-type]
            heading=_number(path, ln, "heading_rad", r["heading_rad"], optional=True),
            timestamp=None,
            condition=r["condition"] or None,
        )
        for ln, r in rows
    ]
    _check_unique(path, parsed)
    xy = np.array([[r.a, r.b] for r in parsed])
    heading, timestamp, _, _ = _fill_track(xy, parsed, WALKING_SPEED_MPS)
    table = TraversalTable(
        name=name,
        condition=parsed[0].condition or "unknown",
        image_id=np.array([r.image_id for r in parsed], dtype=np.str_),
        file=np.array([Path(r.image).name for r in parsed], dtype=np.str_),
        timestamp=timestamp,
        x=xy[:, 0].copy(),
        y=xy[:, 1].copy(),
        heading=heading,
    )
    images = [
        (Path(r.image).name, _check_image(src / r.image, f"{path}, row {r.lineno}")) for r in parsed
    ]
    return table, images


def import_gardens_point(src: str | Path, out: str | Path, *, overwrite: bool = False) -> MapBundle:
    """Import the Gardens Point Walking subset (``poses.csv`` layout) into a bundle.

    The data has no timestamps: they are derived from the walking order at
    1.4 m/s (recorded in the manifest's source).
    """
    src = Path(src)
    path = src / "poses.csv"
    if not path.is_file():
        raise ImportErrorDetail(f"{path}: no such file (expected the Gardens Point poses.csv)")
    by_trav = _gardens_rows(path)
    built = [(name, *_gardens_traversal(src, path, name, rows)) for name, rows in by_trav.items()]
    bundle = MapBundle.create(
        out,
        name=Path(out).name,
        source={
            "kind": "gardens-point",
            "path": str(src.resolve()),
            "timestamps": f"derived from walking order at {WALKING_SPEED_MPS} m/s",
            "citation": "A. Glover, Day and Night, Left and Right (Gardens Point Walking), QUT 2014",
        },
        overwrite=overwrite,
    )
    for _name, table, images in built:
        bundle.add_traversal(table, iter(images), role="database")
    return bundle
