"""Textures of street furniture and movers: trees, poles, signs, hedges, walls, cars, people.

Each function takes its own generator and returns an (h, w, 4) texel image (row 0 at
the top of the object). Cylinder textures are ``2 pi r`` metres wide and wrap.
"""

from __future__ import annotations

import cv2
import numpy as np

from app.sim.facades import FONTS, SIGN_COLOURS, block_courses, jitter, put_text_fit, word
from app.sim.textures import EMIT_BASE, SNOW_MAX, U8, fbm, shade, snow_top, value_noise, with_aux


def _size(width_m: float, height_m: float, ppm: float) -> tuple[int, int]:
    return max(4, int(round(height_m * ppm))), max(4, int(round(width_m * ppm)))


def canopy_texture(rng: np.random.Generator, radius: float, height_m: float, ppm: float) -> U8:
    """Leaf clusters: overlapping discs of several greens at two scales, snow on top."""
    h, w = _size(2 * np.pi * radius, height_m, ppm)
    base = jitter(
        rng, ((60, 100, 45), (80, 115, 50), (50, 85, 55), (105, 120, 50))[int(rng.integers(4))], 12
    )
    rgb = shade(base, fbm(rng, (h, w), (ppm * 0.8, ppm * 0.25)), 0.5)
    for scale, count in ((0.45, 0.6), (0.18, 2.5)):
        n = int(count * w * h / (scale * ppm) ** 2 / 4)
        xs, ys = rng.integers(0, w, n), rng.integers(0, h, n)
        rs = (rng.uniform(0.5, 1.0, n) * scale * ppm).astype(int) + 1
        tints = rng.uniform(0.55, 1.4, n)
        for x, y, r, t in zip(xs, ys, rs, tints, strict=True):
            cv2.circle(
                rgb,
                (int(x), int(y)),
                int(r),
                jitter(rng, base, 8) if t > 1 else tuple(int(c * t) for c in base),
                -1,
            )
    tex = with_aux(rgb)
    tex[: h // 3, :, 3] = (value_noise(rng, (h // 3, w), ppm * 0.3) > 0.45) * SNOW_MAX
    return tex


def bark_texture(rng: np.random.Generator, radius: float, height_m: float, ppm: float) -> U8:
    """Vertical furrows of a trunk: noise stretched along the trunk."""
    h, w = _size(2 * np.pi * radius, height_m, ppm)
    field = np.asarray(cv2.resize(fbm(rng, (max(4, h // 6), w), (3.0, 1.5)), (w, h)), np.float64)
    return with_aux(shade(jitter(rng, (90, 75, 60), 15), field, 0.6))


def pole_texture(rng: np.random.Generator, radius: float, height_m: float, ppm: float) -> U8:
    """A metal pole with bands and a sticker or two; its cap carries snow."""
    h, w = _size(2 * np.pi * radius, height_m, ppm)
    rgb = shade(jitter(rng, (110, 112, 115), 20), fbm(rng, (h, w), (ppm, ppm / 4)), 0.2)
    for _ in range(int(rng.integers(1, 4))):
        y = h - int(rng.uniform(0.0, min(3.0, height_m)) * ppm)
        band = max(2, int(rng.uniform(0.1, 0.4) * ppm))
        rgb[max(0, y - band) : y] = jitter(rng, SIGN_COLOURS[int(rng.integers(9))], 30)
    tex = with_aux(rgb)
    snow_top(tex, 2)
    return tex


def lamp_texture(rng: np.random.Generator, radius: float, height_m: float, ppm: float) -> U8:
    """A lamp head: dark housing with an emitting lens along its lower half."""
    h, w = _size(2 * np.pi * radius, height_m, ppm)
    rgb = np.full((h, w, 3), jitter(rng, (60, 60, 65), 10), dtype=np.uint8)
    rgb[h // 2 :] = (235, 225, 190)
    tex = with_aux(rgb)
    tex[h // 2 :, :, 3] = 255
    snow_top(tex, max(1, h // 4))
    return tex


def sign_texture(rng: np.random.Generator, width_m: float, height_m: float, ppm: float) -> U8:
    """A road or shop sign: border, coloured field, symbol or words; snow on its top edge."""
    h, w = _size(width_m, height_m, ppm)
    bg = SIGN_COLOURS[int(rng.integers(len(SIGN_COLOURS)))]
    rgb = np.full((h, w, 3), (235, 235, 235), dtype=np.uint8)
    border = max(1, int(0.05 * ppm))
    cv2.rectangle(rgb, (border, border), (w - 1 - border, h - 1 - border), bg, -1)
    fg = (255, 255, 255) if sum(bg) < 380 else (20, 20, 20)
    _sign_symbol(rng, rgb, fg)
    aux = np.zeros((h, w), dtype=np.uint8)
    if rng.random() < 0.3:
        aux[:] = EMIT_BASE + 40
    tex = with_aux(rgb, aux)
    snow_top(tex, max(1, int(0.05 * ppm)))
    return tex


def _sign_symbol(rng: np.random.Generator, rgb: U8, fg: tuple[int, ...]) -> None:
    """Words, a ringed number (speed limit) or an arrow, in place."""
    h, w = rgb.shape[:2]
    kind = int(rng.integers(3))
    if kind == 0:
        put_text_fit(rgb, word(rng, 2, 6), (0, 0, w, h), fg, FONTS[int(rng.integers(5))])
    elif kind == 1:
        c, r = (w // 2, h // 2), int(min(w, h) * 0.35)
        cv2.circle(rgb, c, r, fg, max(1, r // 4))
        box = (c[0] - r, c[1] - r, c[0] + r, c[1] + r)
        put_text_fit(rgb, str(int(rng.integers(1, 99))), box, fg, FONTS[0])
    else:
        xs = (w // 5, w // 2, w // 2, 4 * w // 5, 4 * w // 5, w // 2, w // 2)
        ys = (h // 2, h // 5, h // 3, h // 3, 2 * h // 3, 2 * h // 3, 4 * h // 5)
        pts = np.array(list(zip(xs, ys, strict=True)), np.int32)
        cv2.fillPoly(rgb, [pts if rng.random() < 0.5 else pts * [-1, 1] + [w, 0]], fg)


def hedge_texture(rng: np.random.Generator, width_m: float, height_m: float, ppm: float) -> U8:
    """Clipped hedge: dense small leaf blobs; a snow crest."""
    h, w = _size(width_m, height_m, ppm)
    field = fbm(rng, (h, w), (ppm * 0.6, ppm * 0.15, ppm * 0.05))
    tex = with_aux(shade(jitter(rng, (55, 90, 40), 15), field, 0.7))
    snow_top(tex, int(0.15 * ppm))
    return tex


def wall_texture(rng: np.random.Generator, width_m: float, height_m: float, ppm: float) -> U8:
    """A low garden wall of stone blocks with a coping stone that carries snow."""

    h, w = _size(width_m, height_m, ppm)
    base = jitter(rng, (150, 140, 125), 35)
    rgb = shade(base, fbm(rng, (h, w), (ppm, ppm / 4)), 0.25)
    block_courses(
        rng,
        rgb,
        ppm,
        brick_w=rng.uniform(0.4, 0.8),
        course=rng.uniform(0.2, 0.35),
        mortar=jitter(rng, base, 40),
    )
    rgb[: max(2, int(0.1 * ppm))] = jitter(rng, (180, 175, 165), 20)
    tex = with_aux(rgb)
    snow_top(tex, int(0.08 * ppm))
    return tex


def car_side_texture(
    rng: np.random.Generator, length_m: float, height_m: float, ppm: float, colour: tuple[int, ...]
) -> U8:
    """Side of a car: body colour, window band, door seams, wheels; snow on the roof edge."""
    h, w = _size(length_m, height_m, ppm)
    rgb = shade(colour, fbm(rng, (h, w), (ppm, ppm / 3)), 0.12)
    y_win0, y_win1 = int(0.05 * h), int(0.42 * h)
    cv2.rectangle(rgb, (int(0.2 * w), y_win0), (int(0.85 * w), y_win1), (40, 45, 55), -1)
    cv2.line(rgb, (int(0.52 * w), y_win0), (int(0.52 * w), h - int(0.3 * h)), (20, 20, 20), 1)
    r = int(0.22 * h)
    for cx in (int(0.18 * w), int(0.82 * w)):
        cv2.circle(rgb, (cx, h - r // 2), r, (25, 25, 25), -1)
        cv2.circle(rgb, (cx, h - r // 2), r // 2, (150, 150, 155), -1)
    tex = with_aux(rgb)
    snow_top(tex, 2)
    return tex


def car_end_texture(
    rng: np.random.Generator,
    width_m: float,
    height_m: float,
    ppm: float,
    colour: tuple[int, ...],
    front: bool,
) -> U8:
    """Front (headlights, emitting) or rear (tail lights) of a car with a number plate."""
    h, w = _size(width_m, height_m, ppm)
    rgb = shade(colour, fbm(rng, (h, w), (ppm,)), 0.1)
    aux = np.zeros((h, w), dtype=np.uint8)
    cv2.rectangle(
        rgb, (int(0.1 * w), int(0.05 * h)), (int(0.9 * w), int(0.4 * h)), (40, 45, 55), -1
    )
    light = (240, 240, 220) if front else (200, 20, 20)
    for x0 in (int(0.05 * w), int(0.75 * w)):
        box = (x0, int(0.5 * h), x0 + int(0.2 * w), int(0.62 * h))
        cv2.rectangle(rgb, box[:2], box[2:], light, -1)
        aux[box[1] : box[3], box[0] : box[2]] = 255 if front else EMIT_BASE + 50
    plate = (int(0.35 * w), int(0.66 * h), int(0.65 * w), int(0.78 * h))
    cv2.rectangle(rgb, plate[:2], plate[2:], (235, 235, 235), -1)
    put_text_fit(rgb, word(rng, 5, 7), plate, (20, 20, 20), FONTS[0])
    return with_aux(rgb, aux)


def person_texture(rng: np.random.Generator, radius: float, height_m: float, ppm: float) -> U8:
    """A pedestrian wrapped on a cylinder: hair, face, coat, trousers, shoes."""
    h, w = _size(2 * np.pi * radius, height_m, ppm)
    rgb = np.zeros((h, w, 3), dtype=np.uint8)
    bands = (
        (0.0, 0.06, jitter(rng, (50, 35, 25), 30)),
        (0.06, 0.14, jitter(rng, (200, 160, 130), 40)),
        (0.14, 0.55, jitter(rng, SIGN_COLOURS[int(rng.integers(9))], 40)),
        (0.55, 0.95, jitter(rng, (50, 55, 80), 40)),
        (0.95, 1.0, (25, 25, 25)),
    )
    for a, b, colour in bands:
        rgb[int(a * h) : int(b * h) + 1] = colour
    field = fbm(rng, (h, w), (ppm / 4,))
    return with_aux((rgb * (0.85 + 0.3 * field[..., None])).clip(0, 255).astype(np.uint8))
