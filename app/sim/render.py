"""2.5-D column ray casting into a geometry buffer (albedo, aux, depth, normals).

Each image column casts one ray in the ground plane. The ray meets vertical
primitives at forward depths ``t``; a primitive spanning heights ``[zlo, zhi]`` covers
rows ``cy - fy (z - h) / t`` for ``z`` in that span, so layers are painted far to near
and row ``v`` of a layer shows height ``z = h - (v - cy) t / fy`` of it. Rows below the
horizon that no layer covers see the ground at depth ``h fy / (v - cy)``; the rest is
sky. Texture level follows the footprint of a pixel on the surface (mip-mapping), so
distant facades are filtered instead of aliased: aliasing would make keypoints flicker
from frame to frame, and repeatability is the point of the exercise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray, Pose2
from app.sim.camera import Camera
from app.sim.geometry import Hits, Primitives, intersect
from app.sim.texmap import texture_maps
from app.sim.world import World

F32 = npt.NDArray[np.float32]
MAX_LAYERS = 12


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel scene attributes, (h, w) unless stated, for the condition shaders.

    ``albedo`` (h, w, 3) in [0, 1]; ``snow`` and ``emit`` in [0, 1]; ``kind`` SKY,
    GROUND or SURFACE; ``depth`` forward metres (inf for sky); ``z`` height of the
    point; ``nx, ny`` map-frame normal of vertical surfaces (0 for ground and sky);
    ``base_row`` (w,) the row where the nearest standing surface meets the ground.
    """

    albedo: F32
    snow: F32
    emit: F32
    kind: npt.NDArray[np.uint8]
    depth: F32
    z: F32
    nx: F32
    ny: F32
    base_row: F32
    camera: Camera
    pose: Pose2


def render_gbuffer(
    world: World, camera: Camera, pose: Pose2, movers: Primitives | None = None
) -> GBuffer:
    """Cast the columns of ``camera`` at ``pose`` against the world (and movers)."""
    origin = np.array([pose.x, pose.y])
    fwd = np.array([np.cos(pose.heading), np.sin(pose.heading)])
    left = np.array([-fwd[1], fwd[0]])
    dirs = fwd[None, :] + camera.slopes()[:, None] * left[None, :]
    prims = world.prims if movers is None else Primitives.concat([world.prims, movers])
    prims = prims.take(_visible(prims, origin, fwd, left, camera))
    hits = intersect(prims, origin, dirs)
    layers = _sorted_layers(hits, prims, camera)
    layer = _paint(layers, camera)
    maps = texture_maps(layer, layers, world, camera, origin, dirs)
    atlas = world.atlas
    mx, my = maps.pop("map_x"), maps.pop("map_y")
    rgbs = cv2.remap(atlas.rgbs, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    emit = cv2.remap(atlas.emit, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    scale = np.float32(1.0 / 255.0)
    return GBuffer(
        albedo=np.multiply(cv2.cvtColor(rgbs, cv2.COLOR_RGBA2RGB), scale, dtype=np.float32),
        snow=np.multiply(cv2.extractChannel(rgbs, 3), scale, dtype=np.float32),
        emit=np.multiply(emit, scale, dtype=np.float32),
        **maps,
        base_row=np.asarray(layers["base_row"], dtype=np.float32),
        camera=camera,
        pose=pose,
    )


def _visible(
    prims: Primitives, origin: FloatArray, fwd: FloatArray, left: FloatArray, camera: Camera
) -> npt.NDArray[np.int64]:
    """Indices of primitives whose bounding circle reaches into the view frustum."""
    rel_x, rel_y = prims.cx - origin[0], prims.cy - origin[1]
    ahead = rel_x * fwd[0] + rel_y * fwd[1]
    side = rel_x * left[0] + rel_y * left[1]
    b = prims.bound
    half = camera.cx / camera.fx
    ok = (ahead > -b) & (ahead < camera.max_range + b)
    ok &= np.abs(side) - b * np.sqrt(1.0 + half * half) < half * np.maximum(ahead, 0.0) + 0.5
    return np.flatnonzero(ok)


def _sorted_layers(hits: Hits, prims: Primitives, camera: Camera) -> dict[str, FloatArray]:
    """The nearest hits per column, near to far, truncated behind full-height blockers.

    A hit that reaches the ground and the top of the image hides everything behind it.
    """
    k = min(MAX_LAYERS, hits.t.shape[1])
    order = np.argsort(hits.t, axis=1, kind="stable")[:, :k]
    take = {
        n: np.take_along_axis(getattr(hits, n), order, axis=1)
        for n in ("t", "s", "zlo", "zhi", "slant", "nx", "ny")
    }
    valid = np.isfinite(take["t"])
    safe_t = np.where(valid, take["t"], 1.0)
    top = camera.cy - camera.fy * (take["zhi"] - camera.height_m) / safe_t
    bot = camera.cy - camera.fy * (take["zlo"] - camera.height_m) / safe_t
    blocker = valid & (top <= 0.0) & (take["zlo"] <= 0.0)
    valid &= ~(np.cumsum(blocker, axis=1) - blocker > 0)
    standing = np.where(valid & (take["zlo"] <= 0.05), bot, -np.inf)
    base = standing.max(axis=1) if k else np.full(camera.width, -np.inf)
    take.update(
        top=np.where(valid, top, 0.0),
        bot=np.where(valid, bot, 0.0),
        valid=valid,
        base_row=np.minimum(base, camera.height).astype(np.float32),
        tex=prims.tex[order],
        ztex=prims.z1[order],
    )
    return take


def _paint(layers: dict[str, FloatArray], camera: Camera) -> npt.NDArray[np.int8]:
    """Painter's algorithm: the layer index seen at each pixel (-1 where none).

    Only the band of rows a layer can touch is compared: far layers are thin strips
    near the horizon, so this is most of the saving.
    """
    h = camera.height
    layer = np.full((h, camera.width), -1, dtype=np.int8)
    valid = layers["valid"]
    n = int(valid.sum(axis=1).max()) if valid.size else 0
    rows = np.arange(h, dtype=np.int16)[:, None]
    for k in range(n - 1, -1, -1):
        ok = valid[:, k]
        if not ok.any():
            continue
        # pixel row r (centre r + 0.5) is covered when top <= r + 0.5 < bot
        top = np.clip(np.ceil(layers["top"][:, k] - 0.5), 0, h).astype(np.int16)
        bot = np.clip(np.ceil(layers["bot"][:, k] - 0.5), 0, h).astype(np.int16)
        top[~ok.astype(bool)], bot[~ok.astype(bool)] = h, 0
        r0, r1 = int(top.min()), int(bot.max())
        if r1 <= r0:
            continue
        band = rows[r0:r1]
        mask = (band >= top[None, :]) & (band < bot[None, :])
        np.putmask(layer[r0:r1], mask, np.int8(k))
    return layer
