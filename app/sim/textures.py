"""Texture primitives: seeded noise, the RGBA-plus-aux texel format, mip pyramids, atlas.

A texture is an (h, w, 4) uint8 image: RGB albedo plus an ``aux`` channel that the
conditions read. ``aux`` in 1..127 is snow cover (ledges, tops of walls: the horizontal
surfaces a 2.5-D world cannot model as geometry) and 128..255 is light emission (lit
windows, lamps, headlights), decoded when sampled. Every texture of the world
lives in one :class:`TextureAtlas`: all mip levels of all textures packed into one
image, so a frame samples any mixture of surfaces with one ``cv2.remap``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

U8 = npt.NDArray[np.uint8]
MIN_MIP_SIZE = 2
SNOW_MAX = 127
EMIT_BASE = 128


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> FloatArray:
    """Smooth noise in [0, 1] with features about ``cell`` texels across (bicubic lattice)."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / cell)) + 2), max(2, int(np.ceil(w / cell)) + 2)
    grid = rng.random((gh, gw)).astype(np.float32)
    big = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
    return np.clip(big[:h, :w], 0.0, 1.0).astype(np.float64)


def fbm(rng: np.random.Generator, shape: tuple[int, int], cells: Sequence[float]) -> FloatArray:
    """Fractal noise: octaves of :func:`value_noise` with amplitude halving per octave."""
    total = np.zeros(shape)
    norm = 0.0
    for i, cell in enumerate(cells):
        amp = 0.5**i
        total += amp * value_noise(rng, shape, max(cell, 1.0))
        norm += amp
    return total / norm


def shade(base: Sequence[float], field: FloatArray, amount: float) -> U8:
    """An RGB image of colour ``base`` (0..255) modulated by ``field`` in [0, 1]."""
    gain = 1.0 + amount * (field - 0.5) * 2.0
    rgb = np.asarray(base, dtype=np.float64)[None, None, :] * gain[..., None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def with_aux(rgb: U8, aux: U8 | None = None) -> U8:
    """Stack an RGB image and its aux channel into the (h, w, 4) texel format."""
    if aux is None:
        aux = np.zeros(rgb.shape[:2], dtype=np.uint8)
    return np.ascontiguousarray(np.dstack([rgb, aux]))


def snow_top(tex: U8, rows: int, amount: float = 1.0) -> None:
    """Mark the top ``rows`` texel rows of a texture as snow-covered (in place)."""
    tex[: max(1, rows), :, 3] = np.uint8(round(SNOW_MAX * amount))


def mip_pyramid(tex: U8) -> list[U8]:
    """Level 0 is the texture; each next level is Gaussian-filtered and halved."""
    levels = [tex]
    while min(levels[-1].shape[:2]) >= 2 * MIN_MIP_SIZE:
        levels.append(np.asarray(cv2.pyrDown(levels[-1]), dtype=np.uint8))
    return levels


@dataclass(frozen=True)
class TextureAtlas:
    """All mip levels of all textures packed into two 2-D images, for ``cv2.remap``.

    ``rgbs`` (H, W, 4) holds RGB and snow cover, ``emit`` (H, W) light emission: both
    may be filtered bilinearly (the packed aux code may not, hence the split). Level
    ``l`` of texture ``i`` sits at column ``x[i, l]``, row ``y[i, l]`` with size
    ``width[i, l]`` x ``height[i, l]`` (levels past a texture's last repeat its last),
    inside a one-texel border that repeats the opposite column (so ``u`` wraps) and the
    edge row (so ``v`` clamps). ``ppm[i]`` is texels per metre at level 0.
    """

    rgbs: U8
    emit: U8
    x: npt.NDArray[np.int64]
    y: npt.NDArray[np.int64]
    width: npt.NDArray[np.int64]
    height: npt.NDArray[np.int64]
    ppm: FloatArray

    @property
    def n_levels(self) -> int:
        return int(self.x.shape[1])

    @classmethod
    def build(
        cls, textures: Sequence[U8], ppm: Sequence[float], atlas_width: int = 8192
    ) -> TextureAtlas:
        pyramids = [mip_pyramid(t) for t in textures]
        n_levels = max(len(p) for p in pyramids)
        shape = (len(pyramids), n_levels)
        x, y = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
        width, height = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
        for i, pyr in enumerate(pyramids):
            for lev in range(n_levels):
                height[i, lev], width[i, lev] = pyr[min(lev, len(pyr) - 1)].shape[:2]
        atlas_width = max(atlas_width, int(width.max()) + 2)
        rows = _shelf_pack(pyramids, atlas_width, x, y)
        if rows > 32000:
            raise ValueError(f"texture atlas too tall ({rows} rows); cv2.remap needs < 32767")
        rgbs = np.zeros((rows, atlas_width, 4), np.uint8)
        emit = np.zeros((rows, atlas_width), np.uint8)
        for i, pyr in enumerate(pyramids):
            for lev, img in enumerate(pyr):
                _blit(rgbs, emit, img, int(x[i, lev]), int(y[i, lev]))
            x[i, len(pyr) :], y[i, len(pyr) :] = x[i, len(pyr) - 1], y[i, len(pyr) - 1]
        return cls(rgbs, emit, x, y, width, height, np.asarray(ppm, dtype=np.float64))

    def coords(
        self, tex: npt.NDArray[np.int64], level: npt.NDArray[np.int64], u: FloatArray, v: FloatArray
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Atlas coordinates (for ``cv2.remap``) of level-0 texel coordinates ``u, v``.

        ``u`` runs across the texture and wraps; ``v`` runs down and clamps.
        """
        lev = np.minimum(level, self.n_levels - 1)
        scale = np.ldexp(1.0, -lev.astype(np.int32))
        w, h = self.width[tex, lev], self.height[tex, lev]
        fu = np.mod(u * scale - 0.5, w)
        fv = np.clip(v * scale - 0.5, 0.0, h - 1.0)
        ax = self.x[tex, lev] + 1.0 + fu
        ay = self.y[tex, lev] + 1.0 + fv
        return ax.astype(np.float32), ay.astype(np.float32)


def _shelf_pack(
    pyramids: list[list[U8]], atlas_width: int, x: npt.NDArray[np.int64], y: npt.NDArray[np.int64]
) -> int:
    """Place every level (with its border) on shelves, tallest first; returns the height."""
    items = [
        (lvl.shape[0] + 2, lvl.shape[1] + 2, i, k)
        for i, p in enumerate(pyramids)
        for k, lvl in enumerate(p)
    ]
    items.sort(key=lambda it: (-it[0], it[2], it[3]))
    shelf_y, shelf_h, cursor = 0, 0, 0
    for h, w, i, k in items:
        if cursor + w > atlas_width:
            shelf_y, shelf_h, cursor = shelf_y + shelf_h, 0, 0
        x[i, k], y[i, k] = cursor, shelf_y
        cursor += w
        shelf_h = max(shelf_h, h)
    return shelf_y + shelf_h


def _blit(rgbs: U8, emit: U8, img: U8, x0: int, y0: int) -> None:
    """Copy one level with its border into the atlas, splitting the aux code."""
    aux = img[..., 3]
    body = np.empty(img.shape, np.uint8)
    body[..., :3] = img[..., :3]
    body[..., 3] = np.where(aux < EMIT_BASE, np.minimum(aux.astype(np.int32) * 2, 255), 0)
    glow = np.where(aux >= EMIT_BASE, (aux.astype(np.int32) - EMIT_BASE) * 2 + 1, 0).astype(
        np.uint8
    )
    for dst, src in ((rgbs, body), (emit, glow)):
        padded = np.concatenate([src[:, -1:], src, src[:, :1]], axis=1)  # wrap in u
        padded = np.concatenate([padded[:1], padded, padded[-1:]], axis=0)  # clamp in v
        dst[y0 : y0 + padded.shape[0], x0 : x0 + padded.shape[1]] = padded
