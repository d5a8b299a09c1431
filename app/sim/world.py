"""The static world: route, street layout, ground, texture atlas and the movers' wardrobe.

:func:`build_world` is a pure function of its spec and seed (and cached), so a worker
process can rebuild exactly the world its parent built; every texture draws from its
own generator ``default_rng([seed, purpose, index])``, which makes a texture depend
only on its spec and index, not on what was generated before it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray
from app.sim import props
from app.sim.facades import SIGN_COLOURS, WALL_COLOURS, facade_texture, jitter
from app.sim.geometry import Primitives
from app.sim.ground import GroundFrame, ground_texture
from app.sim.layout import PROP_PPM, StreetStyle, TextureSpec, street_layout
from app.sim.route import Route, filleted_polygon
from app.sim.textures import U8, TextureAtlas

N_CARS, N_PEOPLE = 24, 16
CAR_SIZE = (4.4, 1.8, 1.45)  # length, width, height (m)
CAR_Z0 = 0.2  # the body's textured sides start above the road
PERSON_SIZE = (0.25, 1.75)  # radius, height
_LAYOUT, _TEXTURE, _GROUND, _MOVERS = 1, 2, 3, 4


@dataclass(frozen=True, slots=True)
class WorldSpec:
    """What to build: the route polygon with its fillet radii, and the street's style."""

    corners: tuple[tuple[float, float], ...]
    radii: tuple[float, ...]
    style: StreetStyle = StreetStyle()
    ground_ppm: float = 10.0


@dataclass(frozen=True)
class World:
    """Everything a frame needs that does not change between traversals.

    ``lamps`` (n, 3) lamp-head positions; ``car_textures`` (N_CARS, 4) texture indices
    of side, front, back and back when parked (tail lights off); ``person_textures`` (N_PEOPLE,).
    """

    route: Route
    prims: Primitives
    atlas: TextureAtlas
    ground: GroundFrame
    ground_tex: int
    lamps: FloatArray
    car_textures: npt.NDArray[np.int64]
    person_textures: npt.NDArray[np.int64]


def make_texture(spec: TextureSpec, rng: np.random.Generator) -> U8:
    """Generate the texture a :class:`TextureSpec` names."""
    k, size, ppm = spec.kind, spec.size, spec.ppm
    if k == "facade":
        return facade_texture(rng, size[0], size[1], ppm, shop=spec.flag)
    makers: dict[str, Callable[..., U8]] = {
        "canopy": props.canopy_texture,
        "bark": props.bark_texture,
        "pole": props.pole_texture,
        "lamp": props.lamp_texture,
        "sign": props.sign_texture,
        "hedge": props.hedge_texture,
        "wall": props.wall_texture,
        "person": props.person_texture,
    }
    if k in makers:
        return makers[k](rng, *size, ppm)
    raise ValueError(f"unknown texture kind {k!r}")


def _wardrobe(seed: int) -> list[U8]:
    """Cars (side, front, back, back when parked, each) then pedestrians, in that order."""
    rng = np.random.default_rng([seed, _MOVERS])
    out: list[U8] = []
    length, width, height = CAR_SIZE
    for _ in range(N_CARS):
        palette = WALL_COLOURS + SIGN_COLOURS + ((20, 20, 22), (230, 230, 232), (170, 170, 175))
        colour = jitter(rng, palette[int(rng.integers(len(palette)))], 20)
        side_h = height - CAR_Z0
        out.append(props.car_side_texture(rng, length, side_h, PROP_PPM, colour))
        out.append(props.car_end_texture(rng, width, side_h, PROP_PPM, colour, front=True))
        back = props.car_end_texture(rng, width, side_h, PROP_PPM, colour, front=False)
        parked = back.copy()
        parked[..., 3] = 0  # a parked car's tail lights are off
        out += [back, parked]
    for _ in range(N_PEOPLE):
        out.append(props.person_texture(rng, *PERSON_SIZE, PROP_PPM))
    return out


@lru_cache(maxsize=16)
def build_route(spec: WorldSpec) -> Route:
    """The route of ``spec`` (cheap: no textures)."""
    return filleted_polygon(np.asarray(spec.corners), np.asarray(spec.radii))


@lru_cache(maxsize=4)
def build_world(spec: WorldSpec, seed: int) -> World:
    """Build (or fetch from the cache) the world of ``spec`` for ``seed``."""
    route = build_route(spec)
    layout = street_layout(route, np.random.default_rng([seed, _LAYOUT]), spec.style)
    textures = [
        make_texture(t, np.random.default_rng([seed, _TEXTURE, i]))
        for i, t in enumerate(layout.textures)
    ]
    ppm = [t.ppm for t in layout.textures]
    ground, frame = ground_texture(route, np.random.default_rng([seed, _GROUND]), spec.ground_ppm)
    wardrobe = _wardrobe(seed)
    first_mover = len(textures) + 1
    atlas = TextureAtlas.build(
        textures + [ground] + wardrobe, ppm + [spec.ground_ppm] + [PROP_PPM] * len(wardrobe)
    )
    cars = first_mover + np.arange(4 * N_CARS, dtype=np.int64).reshape(N_CARS, 4)
    people = first_mover + 4 * N_CARS + np.arange(N_PEOPLE, dtype=np.int64)
    return World(
        route=route,
        prims=Primitives.from_rows(layout.rows),
        atlas=atlas,
        ground=frame,
        ground_tex=len(textures),
        lamps=np.asarray(layout.lamps, dtype=np.float64).reshape(-1, 3),
        car_textures=cars,
        person_textures=people,
    )
