"""The world's vertical primitives and their intersection with a fan of horizontal rays.

Three kinds stand on (or float above) the ground plane: vertical rectangles
(``SEGMENT``: facades, walls, signs, car sides), vertical cylinders (``CYLINDER``:
poles, trunks, lamp heads, people) and ellipsoids seen as vertical cylinders whose
height shrinks towards their rim (``BLOB``: tree canopies). All of them are stored as
one structure of arrays so a frame intersects every nearby primitive with every image
column in a few vectorised operations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

SEGMENT, CYLINDER, BLOB = 0, 1, 2
IntArray = npt.NDArray[np.int64]
Point = Sequence[float] | npt.NDArray[np.float64]
Row = tuple[float, ...]  # (kind, ax, ay, bx, by, radius, z0, z1, tex)


@dataclass(frozen=True)
class Primitives:
    """Structure of arrays, one row per primitive.

    ``ax, ay, bx, by``: segment end points (cylinders and blobs: centre in ``ax, ay``);
    ``radius``: cylinder / blob radius (segments: 0); ``z0, z1``: bottom and top height;
    ``tex``: texture index in the atlas; ``cx, cy, bound``: bounding circle for culling.
    """

    kind: IntArray
    ax: FloatArray
    ay: FloatArray
    bx: FloatArray
    by: FloatArray
    radius: FloatArray
    z0: FloatArray
    z1: FloatArray
    tex: IntArray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @property
    def cx(self) -> FloatArray:
        return np.where(self.kind == SEGMENT, 0.5 * (self.ax + self.bx), self.ax)

    @property
    def cy(self) -> FloatArray:
        return np.where(self.kind == SEGMENT, 0.5 * (self.ay + self.by), self.ay)

    @property
    def bound(self) -> FloatArray:
        half = 0.5 * np.hypot(self.bx - self.ax, self.by - self.ay)
        return np.where(self.kind == SEGMENT, half, self.radius)

    def take(self, idx: IntArray) -> Primitives:
        return Primitives(*(getattr(self, f.name)[idx] for f in fields(self)))

    @classmethod
    def concat(cls, parts: Sequence[Primitives]) -> Primitives:
        cols = (np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls))
        return cls(*cols)

    @classmethod
    def empty(cls) -> Primitives:
        return cls.from_rows([])

    @classmethod
    def from_rows(cls, rows: Sequence[Row]) -> Primitives:
        """Rows of (kind, ax, ay, bx, by, radius, z0, z1, tex)."""
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, 9)
        kind, tex = arr[:, 0].astype(np.int64), arr[:, 8].astype(np.int64)
        ax, ay, bx, by, radius, z0, z1 = (np.ascontiguousarray(arr[:, i]) for i in range(1, 8))
        return cls(kind, ax, ay, bx, by, radius, z0, z1, tex)


def segment(a: Point, b: Point, z0: float, z1: float, tex: int) -> Row:
    return (SEGMENT, float(a[0]), float(a[1]), float(b[0]), float(b[1]), 0.0, z0, z1, tex)


def cylinder(c: Point, radius: float, z0: float, z1: float, tex: int) -> Row:
    x, y = float(c[0]), float(c[1])
    return (CYLINDER, x, y, x, y, radius, z0, z1, tex)


def blob(c: Point, radius: float, z0: float, z1: float, tex: int) -> Row:
    x, y = float(c[0]), float(c[1])
    return (BLOB, x, y, x, y, radius, z0, z1, tex)


def box(
    centre: Point,
    heading: float,
    length: float,
    width: float,
    z0: float,
    z1: float,
    tex_side: int,
    tex_front: int,
    tex_back: int,
) -> list[Row]:
    """Four segments of an oriented box (sides, front and back), e.g. a car body."""
    c, s = np.cos(heading), np.sin(heading)
    fwd, left = np.array([c, s]) * length / 2, np.array([-s, c]) * width / 2
    p = np.asarray(centre, dtype=np.float64)
    fl, fr, bl, br = p + fwd + left, p + fwd - left, p - fwd + left, p - fwd - left
    # end points ordered so text on the front and back faces reads left to right
    return [
        segment(bl, fl, z0, z1, tex_side),
        segment(fr, br, z0, z1, tex_side),
        segment(fr, fl, z0, z1, tex_front),
        segment(bl, br, z0, z1, tex_back),
    ]


@dataclass(frozen=True)
class Hits:
    """Ray-primitive intersections per image column, (w, m) each.

    ``t``: forward depth (inf where the ray misses); ``s``: texture coordinate along
    the surface in metres; ``zlo, zhi``: vertical extent at that column; ``slant``:
    metres of surface per metre of depth across the column (texture footprint);
    ``nx, ny``: unit surface normal in the map frame, facing the camera.
    """

    t: FloatArray
    s: FloatArray
    zlo: FloatArray
    zhi: FloatArray
    slant: FloatArray
    nx: FloatArray
    ny: FloatArray


def intersect(prims: Primitives, origin: FloatArray, dirs: FloatArray, near: float = 0.3) -> Hits:
    """Intersect rays ``origin + t * dirs[u]`` (dirs (w, 2), forward component 1) with prims.

    ``t`` is forward depth because each direction has unit forward component. Columns
    of the result follow the order of ``prims``.
    """
    dx, dy = dirs[:, 0:1], dirs[:, 1:2]
    shape = (dirs.shape[0], len(prims))
    seg_idx = np.flatnonzero(prims.kind == SEGMENT)
    cyl_idx = np.flatnonzero(prims.kind != SEGMENT)
    out = {k: np.empty(shape) for k in ("t", "s", "slant", "nx", "ny")}
    zlo = np.broadcast_to(prims.z0[None, :], shape).copy()
    zhi = np.broadcast_to(prims.z1[None, :], shape).copy()
    if seg_idx.size:
        for k, v in _intersect_segments(prims.take(seg_idx), origin, dx, dy).items():
            out[k][:, seg_idx] = v
    if cyl_idx.size:
        cyl = prims.take(cyl_idx)
        hit = _intersect_cylinders(cyl, origin, dx, dy)
        for k in out:
            out[k][:, cyl_idx] = hit[k]
        # a blob's silhouette is an ellipse: its height shrinks with the ray's miss distance
        blob_cols = cyl_idx[cyl.kind == BLOB]
        if blob_cols.size:
            shrink = np.sqrt(np.clip(1.0 - hit["miss2"][:, cyl.kind == BLOB], 0.0, 1.0))
            mid = 0.5 * (zhi[:, blob_cols] + zlo[:, blob_cols])
            half = 0.5 * (zhi[:, blob_cols] - zlo[:, blob_cols]) * shrink
            zlo[:, blob_cols], zhi[:, blob_cols] = mid - half, mid + half
    t = np.where(out["t"] > near, out["t"], np.inf)
    return Hits(t, out["s"], zlo, zhi, out["slant"], out["nx"], out["ny"])


def _intersect_segments(
    prims: Primitives, origin: FloatArray, dx: FloatArray, dy: FloatArray
) -> dict[str, FloatArray]:
    ex, ey = (prims.bx - prims.ax)[None, :], (prims.by - prims.ay)[None, :]
    qx, qy = (prims.ax - origin[0])[None, :], (prims.ay - origin[1])[None, :]
    denom = dx * ey - dy * ex
    safe = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
    t = (qx * ey - qy * ex) / safe
    w = (qx * dy - qy * dx) / safe
    length = np.hypot(ex, ey)
    t = np.where((w >= 0.0) & (w <= 1.0) & (np.abs(denom) > 1e-12), t, np.inf)
    nx, ny = -ey / np.maximum(length, 1e-12), ex / np.maximum(length, 1e-12)
    flip = np.where(nx * dx + ny * dy > 0, -1.0, 1.0)  # face the camera
    ray_len = np.hypot(dx, dy)
    cos_inc = np.abs(nx * dx + ny * dy) / ray_len
    slant = ray_len / np.maximum(cos_inc, 0.05)
    return {"t": t, "s": w * length, "slant": slant, "nx": nx * flip, "ny": ny * flip}


def _intersect_cylinders(
    prims: Primitives, origin: FloatArray, dx: FloatArray, dy: FloatArray
) -> dict[str, FloatArray]:
    r = np.maximum(prims.radius, 1e-6)[None, :]
    qx, qy = (origin[0] - prims.ax)[None, :], (origin[1] - prims.ay)[None, :]
    a2 = dx * dx + dy * dy
    b = qx * dx + qy * dy
    c = qx * qx + qy * qy - r * r
    disc = b * b - a2 * c
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / a2, np.inf)
    hx, hy = qx + t * dx, qy + t * dy
    hx, hy = np.where(np.isfinite(t), hx, r), np.where(np.isfinite(t), hy, 0.0)
    angle = np.arctan2(hy, hx)
    miss2 = np.clip((c + r * r - b * b / a2) / (r * r), 0.0, 1.0)  # (miss distance / r)^2
    nx, ny = hx / r, hy / r
    cos_inc = np.sqrt(np.clip(1.0 - miss2, 0.0025, 1.0))
    slant = np.sqrt(a2) / cos_inc
    return {
        "t": t,
        "s": np.mod(angle, 2 * np.pi) * r,
        "slant": slant,
        "nx": nx,
        "ny": ny,
        "miss2": miss2,
    }
