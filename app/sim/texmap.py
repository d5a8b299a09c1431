"""Per-pixel texture coordinates (for one ``cv2.remap`` of the atlas) and scene attributes.

Within one column a layer has one depth, so its texture column, mip level and the
linear map from image row to texture row are per (column, layer). They are worked
out on small (layers + 1, w) tables and spread over the frame with a nearest-neighbour
``cv2.remap`` of the tables by (column, layer index) - far cheaper than gathering and
scattering per pixel. The ground's depth and mip level depend on the row only.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray
from app.sim.camera import GROUND, SKY, SURFACE, Camera
from app.sim.world import World

F32 = npt.NDArray[np.float32]
MAX_GROUND_DEPTH = 400.0
OUTSIDE = -10.0  # an atlas coordinate off the atlas: remap returns black


def mip_level(footprint: FloatArray) -> npt.NDArray[np.int64]:
    """The mip level whose texels are closest to one pixel's footprint (in level-0 texels)."""
    return np.maximum(0, np.floor(np.log2(np.maximum(footprint, 1e-6)) + 0.5)).astype(np.int64)


@lru_cache(maxsize=8)
def _grid(camera: Camera) -> tuple[F32, F32]:
    """Column index and row centre of every pixel, (h, w) float32 each."""
    cols = np.broadcast_to(np.arange(camera.width, dtype=np.float32), (camera.height, camera.width))
    rows = np.broadcast_to(
        (np.arange(camera.height, dtype=np.float32) + 0.5)[:, None], (camera.height, camera.width)
    )
    return np.ascontiguousarray(cols), np.ascontiguousarray(rows)


def _surface_tables(layers: dict[str, FloatArray], world: World, camera: Camera) -> tuple[F32, F32]:
    """Two (k + 1, w, 4) float32 tables; row k (past the last layer) is 'no surface'.

    A: atlas x, atlas y of the level's corner, texture row at image row 0, its slope.
    B: last texture row, depth, normal x, normal y.
    """
    atlas, t = world.atlas, layers["t"]
    tex = layers["tex"]
    t_safe = np.where(np.isfinite(t), t, 1.0)
    ppm = atlas.ppm[tex]
    footprint = np.maximum(t_safe / camera.fy, t_safe / camera.fx * layers["slant"]) * ppm
    level = np.minimum(mip_level(footprint), atlas.n_levels - 1)
    scale = np.ldexp(1.0, -level.astype(np.int32)) * ppm  # texels per metre at that level
    u = np.mod(layers["s"] * scale - 0.5, atlas.width[tex, level])
    # texture row = (ztex - z) * scale - 0.5 with z = h - (v - cy) t / fy at row centre v
    v0 = (layers["ztex"] - camera.height_m - camera.cy * t_safe / camera.fy) * scale - 0.5
    dv = t_safe / camera.fy * scale
    a = np.stack([atlas.x[tex, level] + 1.0 + u, atlas.y[tex, level] + 1.0, v0, dv], axis=-1)
    b = np.stack([atlas.height[tex, level] - 1.0, t, layers["nx"], layers["ny"]], axis=-1)
    none_a = np.array([OUTSIDE, OUTSIDE, 0.0, 0.0])
    none_b = np.array([0.0, np.inf, 0.0, 0.0])
    tables = []
    for table, none in ((a, none_a), (b, none_b)):
        full = np.concatenate(
            [np.swapaxes(table, 0, 1), np.broadcast_to(none, (1, *table.shape[::2]))]
        )
        tables.append(np.ascontiguousarray(full, dtype=np.float32))
    return tables[0], tables[1]


def texture_maps(
    layer: npt.NDArray[np.int8],
    layers: dict[str, FloatArray],
    world: World,
    camera: Camera,
    origin: FloatArray,
    dirs: FloatArray,
) -> dict[str, np.ndarray]:
    """Atlas coordinates ``map_x, map_y`` and ``kind, depth, z, nx, ny`` of every pixel."""
    cols, rows = _grid(camera)
    table_a, table_b = _surface_tables(layers, world, camera)
    k = table_a.shape[0] - 1
    index = np.where(layer < 0, np.int8(k), layer).astype(np.float32)
    a = cv2.remap(table_a, cols, index, cv2.INTER_NEAREST)
    b = cv2.remap(table_b, cols, index, cv2.INTER_NEAREST)
    surface = layer >= 0
    v = np.minimum(np.maximum(a[..., 2] + rows * a[..., 3], 0.0), b[..., 0])
    map_x, map_y, depth = a[..., 0].copy(), a[..., 1] + v, b[..., 1].copy()
    z = np.float32(camera.height_m) - (rows - np.float32(camera.cy)) * depth / np.float32(camera.fy)
    z[~surface] = 0.0
    r0 = int(camera.cy) + 1  # ground rows start just below the horizon
    ground = ~surface[r0:] & (rows[r0:] > camera.cy + 0.5)
    gx, gy, gd = _ground_maps(world, camera, origin, dirs, rows[r0:, 0])
    for full, part in ((map_x, gx), (map_y, gy), (depth, gd)):
        np.copyto(full[r0:], part, where=ground)
    kind = np.where(surface, np.uint8(SURFACE), np.uint8(SKY))
    kind[r0:][ground] = GROUND
    return {
        "map_x": map_x,
        "map_y": map_y,
        "kind": kind,
        "depth": depth,
        "z": z,
        "nx": np.where(surface, b[..., 2], 0.0).astype(np.float32),
        "ny": np.where(surface, b[..., 3], 0.0).astype(np.float32),
    }


def _ground_maps(
    world: World, camera: Camera, origin: FloatArray, dirs: FloatArray, rows: F32
) -> tuple[F32, F32, F32]:
    """Atlas x, y and depth of the ground seen by ``rows`` (centres) in every column."""
    g, atlas, tex = world.ground, world.atlas, world.ground_tex
    d = np.minimum(
        camera.height_m * camera.fy / np.maximum(rows - camera.cy, 1e-3), MAX_GROUND_DEPTH
    )
    along = d * d / (camera.height_m * camera.fy)  # metres per row, along the view
    level = np.minimum(mip_level(np.sqrt(along * d / camera.fx) * g.ppm), atlas.n_levels - 1)
    scale = (np.ldexp(1.0, -level.astype(np.int32)) * g.ppm)[:, None].astype(np.float32)
    d32 = d.astype(np.float32)[:, None]
    ox, oy = np.float32(origin[0] - g.x0), np.float32(g.y0 - origin[1])
    u = (ox + d32 * dirs[:, 0].astype(np.float32)[None, :]) * scale - np.float32(0.5)
    v = (oy - d32 * dirs[:, 1].astype(np.float32)[None, :]) * scale - np.float32(0.5)
    wmax = (atlas.width[tex, level] - 1).astype(np.float32)[:, None]
    hmax = (atlas.height[tex, level] - 1).astype(np.float32)[:, None]
    gx = (
        np.minimum(np.maximum(u, 0.0), wmax) + (atlas.x[tex, level] + 1).astype(np.float32)[:, None]
    )
    gy = (
        np.minimum(np.maximum(v, 0.0), hmax) + (atlas.y[tex, level] + 1).astype(np.float32)[:, None]
    )
    return gx, gy, np.broadcast_to(d32, gx.shape)
