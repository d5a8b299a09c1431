"""Street layout: what stands where along the route, and which texture each thing wears.

Both sides of every straight (and gentle curve) get a frontage of lots, each a building
facade with side walls, or a gap (hedge, garden wall, billboard, or open ground that
shows the second row of buildings behind). Trees, lamp posts, signs and bins line the
pavements. The layout only names textures (:class:`TextureSpec`); the world generates
them, each from its own seed, so layout and texture generation stay independent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.sim.geometry import Row, blob, cylinder, segment
from app.sim.ground import PAVEMENT, ROAD_HALF
from app.sim.route import Route, RoutePiece

GENTLE_CURVATURE = 1.0 / 50.0
FACADE_PPM, BACK_PPM, PROP_PPM = 32.0, 14.0, 28.0


@dataclass(frozen=True, slots=True)
class TextureSpec:
    """A texture to generate: generator ``kind``, sizes in metres, texels per metre."""

    kind: str
    size: tuple[float, ...]
    ppm: float
    flag: bool = False


@dataclass(frozen=True, slots=True)
class StreetStyle:
    """Densities of the street: how built-up, how green, how much furniture."""

    building_p: float = 0.75
    lot_m: tuple[float, float] = (8.0, 22.0)
    height_m: tuple[float, float] = (6.0, 17.0)
    tree_spacing_m: tuple[float, float] = (9.0, 22.0)
    lamp_spacing_m: float = 32.0
    sign_spacing_m: float = 30.0


@dataclass
class Layout:
    """Primitive rows (see :meth:`Primitives.from_rows`), texture specs and lamp heads."""

    rows: list[Row] = field(default_factory=list)
    textures: list[TextureSpec] = field(default_factory=list)
    lamps: list[tuple[float, float, float]] = field(default_factory=list)

    def texture(self, spec: TextureSpec) -> int:
        self.textures.append(spec)
        return len(self.textures) - 1


def street_layout(route: Route, rng: np.random.Generator, style: StreetStyle) -> Layout:
    """Lay out both sides of every straight and gentle curve of ``route``."""
    out = Layout()
    for i, piece in enumerate(route.pieces):
        if abs(piece.curvature) > GENTLE_CURVATURE:
            continue
        for side in (1.0, -1.0):
            _frontage(out, route, piece, side, rng, style)
            _backdrop(out, route, piece, side, rng, style)
            _trees(out, route, piece, side, rng, style)
        _lamps(out, route, piece, 1.0 if i % 2 else -1.0, rng, style)
        _signs(out, route, piece, rng, style)
    return out


def _lots(
    piece: RoutePiece, rng: np.random.Generator, lot_m: tuple[float, float], margin: float = 0.5
) -> list[tuple[float, float]]:
    """Consecutive (start, end) arc lengths covering the piece, shorter on curves."""
    lo, hi = lot_m if piece.curvature == 0 else (min(lot_m[0], 8.0), min(lot_m[1], 12.0))
    s, end = piece.s0 + margin, piece.s0 + piece.length - margin
    lots = []
    while s < end - 3.0:
        length = min(rng.uniform(lo, hi), end - s)
        lots.append((s, s + length))
        s += length + (rng.uniform(0.0, 1.5) if rng.random() < 0.5 else 0.0)
    return lots


def _ends(route: Route, a: float, b: float, lateral: float) -> tuple[np.ndarray, np.ndarray]:
    """Chord end points of a lot, ordered so its texture reads left to right from the road."""
    pts = route.offset_points(np.array([a, b]), np.full(2, lateral))
    return (pts[0], pts[1]) if lateral > 0 else (pts[1], pts[0])


def _frontage(
    out: Layout,
    route: Route,
    piece: RoutePiece,
    side: float,
    rng: np.random.Generator,
    style: StreetStyle,
) -> None:
    for a, b in _lots(piece, rng, style.lot_m):
        setback = 0.0 if rng.random() < 0.5 else rng.uniform(0.5, 3.5)
        lateral = side * (PAVEMENT + setback)
        p, q = _ends(route, a, b, lateral)
        if rng.random() < style.building_p:
            height = rng.uniform(*style.height_m)
            shop = bool(rng.random() < 0.55)
            tex = out.texture(TextureSpec("facade", (b - a, height), FACADE_PPM, shop))
            out.rows.append(segment(p, q, 0.0, height, tex))
            _side_walls(out, route, p, q, side, height, rng)
        else:
            _gap(out, route, a, b, side, setback, rng)


def _side_walls(
    out: Layout,
    route: Route,
    p: np.ndarray,
    q: np.ndarray,
    side: float,
    height: float,
    rng: np.random.Generator,
) -> None:
    """The building's flanks, running back from the facade (seen past setbacks and gaps)."""
    along = (q - p) / max(np.linalg.norm(q - p), 1e-9)
    away = np.array([-along[1], along[0]])  # facade normal pointing away from the road
    depth = rng.uniform(7.0, 12.0)
    for corner in (p, q):
        tex = out.texture(TextureSpec("facade", (depth, height), BACK_PPM, False))
        out.rows.append(segment(corner, corner + depth * away, 0.0, height, tex))


def _gap(
    out: Layout,
    route: Route,
    a: float,
    b: float,
    side: float,
    setback: float,
    rng: np.random.Generator,
) -> None:
    """An open lot: a hedge, a garden wall, a billboard, or nothing at all."""
    kind = rng.choice(["hedge", "wall", "billboard", "open"], p=[0.3, 0.3, 0.2, 0.2])
    p, q = _ends(route, a, b, side * (PAVEMENT + 0.3 + setback))
    if kind in ("hedge", "wall"):
        height = rng.uniform(0.9, 1.8) if kind == "hedge" else rng.uniform(0.6, 1.3)
        tex = out.texture(TextureSpec(str(kind), (b - a, height), PROP_PPM))
        out.rows.append(segment(p, q, 0.0, height, tex))
    elif kind == "billboard":
        mid = 0.5 * (a + b)
        width = min(b - a - 1.0, rng.uniform(4.0, 6.0))
        p, q = _ends(route, mid - width / 2, mid + width / 2, side * (PAVEMENT + 1.0 + setback))
        z0 = rng.uniform(2.0, 3.0)
        tex = out.texture(TextureSpec("sign", (width, 3.0), PROP_PPM))
        out.rows.append(segment(p, q, z0, z0 + 3.0, tex))
        for leg in (p + 0.2 * (q - p), p + 0.8 * (q - p)):
            out.rows.append(
                cylinder(leg, 0.1, 0.0, z0, out.texture(TextureSpec("pole", (0.1, z0), PROP_PPM)))
            )


def _backdrop(
    out: Layout,
    route: Route,
    piece: RoutePiece,
    side: float,
    rng: np.random.Generator,
    style: StreetStyle,
) -> None:
    """The second row: taller, plainer buildings 14-28 m behind the pavement.

    It keeps 30 m clear of the piece's ends, where it would stand in the cross street.
    """
    for a, b in _lots(piece, rng, (15.0, 35.0), margin=30.0):
        if rng.random() < 0.15:
            continue
        lateral = side * (PAVEMENT + rng.uniform(14.0, 28.0))
        p, q = _ends(route, a, b, lateral)
        height = rng.uniform(12.0, 32.0)
        tex = out.texture(TextureSpec("facade", (b - a, height), BACK_PPM, False))
        out.rows.append(segment(p, q, 0.0, height, tex))


def _trees(
    out: Layout,
    route: Route,
    piece: RoutePiece,
    side: float,
    rng: np.random.Generator,
    style: StreetStyle,
) -> None:
    s = piece.s0 + rng.uniform(1.0, style.tree_spacing_m[1])
    while s < piece.s0 + piece.length - 1.0:
        if rng.random() < 0.75:
            c = route.offset_points(np.array([s]), np.array([side * (ROAD_HALF + 1.3)]))[0]
            r_trunk, trunk = rng.uniform(0.12, 0.25), rng.uniform(2.0, 3.2)
            radius = rng.uniform(1.4, 2.6)
            tex = out.texture(TextureSpec("bark", (r_trunk, trunk + 0.5), PROP_PPM))
            out.rows.append(cylinder(c, r_trunk, 0.0, trunk + 0.5, tex))
            z0, z1 = trunk - 0.2 * radius, trunk + 1.7 * radius
            tex = out.texture(TextureSpec("canopy", (radius, z1 - z0), PROP_PPM))
            out.rows.append(blob(c, radius, z0, z1, tex))
        s += rng.uniform(*style.tree_spacing_m)


def _lamps(
    out: Layout,
    route: Route,
    piece: RoutePiece,
    side: float,
    rng: np.random.Generator,
    style: StreetStyle,
) -> None:
    """Lamp posts on one side; the head hangs over the road (a floating cylinder)."""
    for s in np.arange(
        piece.s0 + rng.uniform(2.0, 10.0), piece.s0 + piece.length, style.lamp_spacing_m
    ):
        s_j = s + rng.uniform(-2.0, 2.0)
        pts = route.offset_points(
            np.array([s_j, s_j]), side * np.array([ROAD_HALF + 0.4, ROAD_HALF - 1.4])
        )
        out.rows.append(
            cylinder(
                pts[0], 0.09, 0.0, 7.6, out.texture(TextureSpec("pole", (0.09, 7.6), PROP_PPM))
            )
        )
        out.rows.append(
            cylinder(pts[1], 0.3, 7.2, 7.5, out.texture(TextureSpec("lamp", (0.3, 0.3), PROP_PPM)))
        )
        arm = out.texture(TextureSpec("pole", (0.3, 0.12), PROP_PPM))  # 1.9 m around
        out.rows.append(segment(pts[0], pts[1], 7.4, 7.52, arm))
        out.lamps.append((float(pts[1][0]), float(pts[1][1]), 7.2))


def _signs(
    out: Layout, route: Route, piece: RoutePiece, rng: np.random.Generator, style: StreetStyle
) -> None:
    """Sign posts facing the traffic, and bins, at random sides."""
    s = piece.s0 + rng.uniform(3.0, style.sign_spacing_m)
    while s < piece.s0 + piece.length - 2.0:
        side = float(rng.choice([-1.0, 1.0]))
        post = route.offset_points(np.array([s]), np.array([side * (ROAD_HALF + 0.5)]))[0]
        top = rng.uniform(2.2, 2.8)
        out.rows.append(
            cylinder(post, 0.04, 0.0, top, out.texture(TextureSpec("pole", (0.04, top), PROP_PPM)))
        )
        width, height = rng.uniform(0.6, 1.1), rng.uniform(0.5, 0.9)
        a = route.offset_points(
            np.array([s, s]), side * (ROAD_HALF + 0.5) + np.array([width, -width]) / 2
        )
        tex = out.texture(TextureSpec("sign", (width, height), PROP_PPM * 1.5))
        out.rows.append(segment(a[0], a[1], top, top + height, tex))
        if rng.random() < 0.5:
            b = route.offset_points(np.array([s + 1.5]), np.array([side * (ROAD_HALF + 2.5)]))[0]
            out.rows.append(
                cylinder(b, 0.3, 0.0, 1.0, out.texture(TextureSpec("pole", (0.3, 1.0), PROP_PPM)))
            )
        s += rng.uniform(0.5, 1.5) * style.sign_spacing_m
