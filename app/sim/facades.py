"""Procedural building facades: material, window grid, shop fronts, signage, clutter.

Every facade is drawn from its own generator, so no two are alike: wall material and
colour, floor heights, bay rhythm, window style, which windows are lit at night, the
shop sign's words and colours, posters and drainpipes all vary. Windows, frames and
letters give corners at several scales (bays ~3 m, panes ~0.5 m, glyph strokes ~5 cm),
which is what makes keypoints repeatable from different places on the street.
"""

from __future__ import annotations

import string
from dataclasses import dataclass

import cv2
import numpy as np

from app.sim.textures import EMIT_BASE, SNOW_MAX, U8, fbm, shade, with_aux


@dataclass(frozen=True, slots=True)
class WindowStyle:
    """What the windows of one facade share: frame and glass colour, size, mullions."""

    frame: tuple[int, ...]
    glass: tuple[int, ...]
    w_frac: float  # window width / bay width
    h_frac: float  # window height / floor height
    mullions: int
    skip: bool  # some bays are blank wall


WALL_COLOURS = (
    (150, 72, 58),
    (170, 95, 70),
    (120, 60, 50),
    (196, 178, 150),
    (214, 205, 188),
    (150, 150, 146),
    (110, 112, 118),
    (186, 160, 110),
    (90, 110, 130),
    (140, 160, 130),
    (200, 120, 80),
    (230, 225, 215),
    (95, 80, 75),
    (160, 140, 170),
    (120, 140, 160),
)
SIGN_COLOURS = (
    (200, 30, 30),
    (20, 60, 160),
    (20, 120, 60),
    (240, 200, 30),
    (30, 30, 30),
    (240, 240, 240),
    (150, 30, 120),
    (240, 120, 20),
    (0, 140, 160),
)
FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)


def jitter(rng: np.random.Generator, colour: tuple[int, ...], amount: float) -> tuple[int, ...]:
    """The colour with each channel shifted by up to ``amount`` (0..255 scale)."""
    c = np.asarray(colour, dtype=np.float64) + rng.uniform(-amount, amount, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def word(rng: np.random.Generator, n_min: int = 3, n_max: int = 9) -> str:
    letters = string.ascii_uppercase + string.digits
    return "".join(rng.choice(list(letters), size=int(rng.integers(n_min, n_max + 1))))


def put_text_fit(
    img: U8, text: str, box: tuple[int, int, int, int], colour: tuple[int, ...], font: int
) -> None:
    """Draw ``text`` centred in box (x0, y0, x1, y1), scaled to fit (in place)."""
    x0, y0, x1, y1 = box
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
    scale = min((x1 - x0) * 0.9 / max(tw, 1), (y1 - y0) * 0.7 / max(th, 1))
    if scale <= 0.05:
        return
    thick = max(1, int(round(scale * 2.2)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    org = (x0 + (x1 - x0 - tw) // 2, y0 + (y1 - y0 + th) // 2)
    cv2.putText(img, text, org, font, scale, colour, thick, cv2.LINE_AA)


def wall_material(rng: np.random.Generator, h: int, w: int, ppm: float) -> U8:
    """Wall albedo: brick, stucco, panels, siding or stone in a random colour."""
    base = jitter(rng, WALL_COLOURS[int(rng.integers(len(WALL_COLOURS)))], 18)
    style = int(rng.integers(5))
    rgb = shade(base, fbm(rng, (h, w), (ppm * 3, ppm, ppm / 4)), 0.18)
    if style == 0:  # brick courses with per-brick tint
        block_courses(rng, rgb, ppm, brick_w=0.45, course=0.15, mortar=(190, 185, 175))
    elif style == 1:  # large panels with seams
        block_courses(
            rng,
            rgb,
            ppm,
            brick_w=rng.uniform(1.2, 2.4),
            course=rng.uniform(0.8, 1.6),
            mortar=jitter(rng, base, 50),
        )
    elif style == 2:  # horizontal siding
        for y in np.arange(0, h, max(3, int(ppm * rng.uniform(0.15, 0.3)))):
            rgb[y : y + 1] = (rgb[y : y + 1] * 0.6).astype(np.uint8)
    elif style == 3:  # stone blocks
        block_courses(
            rng,
            rgb,
            ppm,
            brick_w=rng.uniform(0.6, 1.0),
            course=rng.uniform(0.35, 0.5),
            mortar=jitter(rng, (120, 115, 105), 20),
        )
    return rgb


def block_courses(
    rng: np.random.Generator,
    rgb: U8,
    ppm: float,
    brick_w: float,
    course: float,
    mortar: tuple[int, ...],
) -> None:
    """Running-bond blocks with mortar lines and a random tint per block (in place)."""
    h, w = rgb.shape[:2]
    bw, ch = max(3, int(brick_w * ppm)), max(2, int(course * ppm))
    for r, y in enumerate(range(0, h, ch)):
        shift = (bw // 2) * (r % 2)
        xs = np.arange(-shift, w, bw)
        tint = rng.uniform(0.82, 1.12, len(xs))
        for x, t in zip(xs, tint, strict=True):
            xa, xb = max(0, int(x)), min(w, int(x) + bw)
            rgb[y : y + ch, xa:xb] = np.clip(rgb[y : y + ch, xa:xb] * t, 0, 255).astype(np.uint8)
            rgb[y : y + ch, xa : xa + 1] = mortar
        rgb[y : y + 1] = mortar


def facade_texture(
    rng: np.random.Generator, width_m: float, height_m: float, ppm: float, shop: bool
) -> U8:
    """A unique facade ``width_m`` by ``height_m`` at ``ppm`` texels per metre.

    Row 0 is the top of the wall. ``shop`` puts a shop front and sign on the ground
    floor; otherwise the ground floor has a door and windows.
    """
    h, w = max(8, int(round(height_m * ppm))), max(8, int(round(width_m * ppm)))
    rgb = wall_material(rng, h, w, ppm)
    aux = np.zeros((h, w), dtype=np.uint8)
    ground_h = rng.uniform(3.6, 4.6)
    floor_h = rng.uniform(2.9, 3.6)
    n_bays = max(1, int(round(width_m / rng.uniform(2.2, 3.8))))
    style = _window_style(rng)
    lit_p = rng.uniform(0.1, 0.5)
    z = ground_h
    while z + floor_h <= height_m - 0.4:
        _window_row(rng, rgb, aux, ppm, z, floor_h, n_bays, style, lit_p, height_m)
        z += floor_h
    if shop:
        _shop_front(rng, rgb, aux, ppm, ground_h, height_m)
    else:
        _ground_floor(rng, rgb, aux, ppm, ground_h, n_bays, style, height_m)
    _clutter(rng, rgb, ppm, ground_h, height_m)
    _cornice(rng, rgb, aux, ppm)
    return with_aux(rgb, aux)


def _window_style(rng: np.random.Generator) -> WindowStyle:
    frames = ((240, 240, 235), (60, 50, 45), (30, 30, 30), (120, 90, 60))
    return WindowStyle(
        frame=jitter(rng, frames[int(rng.integers(len(frames)))], 15),
        glass=jitter(rng, (55, 70, 85), 15),
        w_frac=float(rng.uniform(0.4, 0.7)),
        h_frac=float(rng.uniform(0.4, 0.6)),
        mullions=int(rng.integers(0, 3)),
        skip=bool(rng.random() < 0.3),
    )


def _window_row(
    rng: np.random.Generator,
    rgb: U8,
    aux: U8,
    ppm: float,
    z_floor: float,
    floor_h: float,
    n_bays: int,
    style: WindowStyle,
    lit_p: float,
    height_m: float,
) -> None:
    """One floor of windows with frames, sills (snow ledges) and lit panes."""
    w = rgb.shape[1]
    bay = w / n_bays
    ww = int(bay * style.w_frac)
    wh = int(floor_h * ppm * style.h_frac)
    y_bottom = int((height_m - z_floor - 0.9) * ppm)
    for b in range(n_bays):
        if style.skip and rng.random() < 0.15:
            continue
        x0 = int(b * bay + (bay - ww) / 2)
        _window(rng, rgb, aux, (x0, y_bottom - wh, x0 + ww, y_bottom), style, ppm, lit_p)


def _window(
    rng: np.random.Generator,
    rgb: U8,
    aux: U8,
    box: tuple[int, int, int, int],
    style: WindowStyle,
    ppm: float,
    lit_p: float,
) -> None:
    x0, y0, x1, y1 = box
    frame = style.frame
    glass = np.asarray(style.glass, dtype=np.float64)
    t = max(1, int(0.06 * ppm))
    grad = np.linspace(1.25, 0.7, max(1, y1 - y0))[:, None, None]
    pane = np.clip(glass * grad * rng.uniform(0.8, 1.3), 0, 255)
    rgb[y0:y1, x0:x1] = pane.astype(np.uint8)
    if rng.random() < 0.35:  # curtain or blind
        cy = y0 + int((y1 - y0) * rng.uniform(0.2, 0.7))
        rgb[y0:cy, x0:x1] = jitter(rng, (200, 190, 170), 50)
    lit = rng.random() < lit_p
    if lit:
        aux[y0:y1, x0:x1] = EMIT_BASE + int(rng.integers(45, 96))
    cv2.rectangle(rgb, (x0, y0), (x1 - 1, y1 - 1), frame, t)
    for m in range(style.mullions):
        xm = x0 + (x1 - x0) * (m + 1) // (style.mullions + 1)
        cv2.line(rgb, (xm, y0), (xm, y1), frame, max(1, t // 2))
    sill = max(2, int(0.1 * ppm))
    rgb[y1 : y1 + sill, max(0, x0 - t) : x1 + t] = jitter(rng, (200, 200, 195), 20)
    aux[y1 : y1 + max(1, sill // 2), max(0, x0 - t) : x1 + t] = SNOW_MAX


def _shop_front(
    rng: np.random.Generator, rgb: U8, aux: U8, ppm: float, ground_h: float, height_m: float
) -> None:
    """Display windows, a door, an optional awning and a sign board with words."""
    h, w = rgb.shape[:2]
    y_ground = h
    y_top = int((height_m - ground_h) * ppm)
    sign_h = int(rng.uniform(0.6, 0.9) * ppm)
    margin = int(0.4 * ppm)
    frame = jitter(rng, SIGN_COLOURS[int(rng.integers(len(SIGN_COLOURS)))], 20)
    rgb[y_top:y_ground, :] = jitter(rng, frame, 30)
    win_top, win_bot = y_top + sign_h + margin, y_ground - int(0.5 * ppm)
    n_win = max(1, int(w / (rng.uniform(2.0, 3.5) * ppm)))
    door = int(rng.integers(n_win))
    for i in range(n_win):
        xa, xb = int(i * w / n_win) + margin // 2, int((i + 1) * w / n_win) - margin // 2
        yb = y_ground if i == door else win_bot
        _display(rng, rgb, aux, (xa, win_top, xb, yb), ppm)
    board = (margin, y_top + margin // 3, w - margin, y_top + margin // 3 + sign_h)
    bg = SIGN_COLOURS[int(rng.integers(len(SIGN_COLOURS)))]
    cv2.rectangle(rgb, board[:2], (board[2], board[3]), bg, -1)
    fg = (255, 255, 255) if sum(bg) < 380 else (20, 20, 20)
    put_text_fit(rgb, word(rng), board, fg, FONTS[int(rng.integers(len(FONTS)))])
    if rng.random() < 0.5:
        aux[board[1] : board[3], board[0] : board[2]] = EMIT_BASE + 60
    aux[y_top : y_top + 2, :] = SNOW_MAX  # the sign's top edge and the fascia ledge


def _display(
    rng: np.random.Generator, rgb: U8, aux: U8, box: tuple[int, int, int, int], ppm: float
) -> None:
    """A shop window with goods behind the glass (coloured blobs) and a frame."""
    x0, y0, x1, y1 = box
    if x1 - x0 < 4 or y1 - y0 < 4:
        return
    inner = rgb[y0:y1, x0:x1]
    inner[:] = jitter(rng, (45, 50, 55), 15)
    for _ in range(int(rng.integers(3, 10))):
        cx, cy = int(rng.integers(0, x1 - x0)), int(rng.integers((y1 - y0) // 3, y1 - y0))
        r = int(rng.uniform(0.1, 0.4) * ppm)
        cv2.circle(inner, (cx, cy), max(1, r), jitter(rng, (150, 130, 110), 100), -1)
    if rng.random() < 0.6:
        aux[y0:y1, x0:x1] = EMIT_BASE + int(rng.integers(40, 96))
    cv2.rectangle(rgb, (x0, y0), (x1 - 1, y1 - 1), (35, 35, 35), max(1, int(0.07 * ppm)))


def _ground_floor(
    rng: np.random.Generator,
    rgb: U8,
    aux: U8,
    ppm: float,
    ground_h: float,
    n_bays: int,
    style: WindowStyle,
    height_m: float,
) -> None:
    """A door with a number plate and windows on the ground floor of a house."""
    h, w = rgb.shape[:2]
    door_bay = int(rng.integers(n_bays))
    bay = w / n_bays
    for b in range(n_bays):
        x0 = int(b * bay + bay * 0.25)
        x1 = int(b * bay + bay * 0.75)
        if b == door_bay:
            y0 = h - int(2.2 * ppm)
            cv2.rectangle(rgb, (x0, y0), (x1, h - 1), jitter(rng, (90, 50, 30), 60), -1)
            cv2.rectangle(rgb, (x0, y0), (x1, h - 1), (30, 30, 30), max(1, int(0.05 * ppm)))
            plate = (x1 + 2, y0, x1 + int(0.4 * ppm), y0 + int(0.3 * ppm))
            cv2.rectangle(rgb, plate[:2], plate[2:], (20, 40, 120), -1)
            put_text_fit(rgb, str(int(rng.integers(1, 200))), plate, (255, 255, 255), FONTS[0])
        else:
            y1 = h - int(1.0 * ppm)
            _window(rng, rgb, aux, (x0, y1 - int(1.4 * ppm), x1, y1), style, ppm, 0.4)


def _clutter(
    rng: np.random.Generator, rgb: U8, ppm: float, ground_h: float, height_m: float
) -> None:
    """Posters, graffiti and a drainpipe: small unique marks that anchor keypoints."""
    h, w = rgb.shape[:2]
    for _ in range(int(rng.integers(0, 4))):
        pw, ph = int(rng.uniform(0.4, 0.9) * ppm), int(rng.uniform(0.6, 1.2) * ppm)
        x, y = int(rng.integers(0, max(1, w - pw))), h - int(rng.uniform(1.0, 2.4) * ppm)
        cv2.rectangle(rgb, (x, y - ph), (x + pw, y), jitter(rng, (200, 200, 200), 55), -1)
        cv2.rectangle(
            rgb,
            (x + pw // 6, y - ph + ph // 6),
            (x + pw // 2, y - ph // 2),
            SIGN_COLOURS[int(rng.integers(len(SIGN_COLOURS)))],
            -1,
        )
        put_text_fit(rgb, word(rng, 2, 5), (x, y - ph // 2, x + pw, y), (20, 20, 20), FONTS[0])
    if rng.random() < 0.6:
        x = int(rng.choice([rng.integers(0, max(1, w // 8)), rng.integers(7 * w // 8, w)]))
        cv2.line(rgb, (x, 0), (x, h), (70, 70, 75), max(1, int(0.1 * ppm)))
    for _ in range(int(rng.integers(0, 3))):
        cx, cy = int(rng.integers(0, w)), h - int(rng.uniform(0.3, 1.5) * ppm)
        axes = (int(rng.uniform(0.3, 1.0) * ppm), int(rng.uniform(0.1, 0.4) * ppm))
        colour = jitter(rng, (120, 60, 160), 100)
        cv2.ellipse(rgb, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, colour, 2)


def _cornice(rng: np.random.Generator, rgb: U8, aux: U8, ppm: float) -> None:
    """A band at the roof line; its top is the ledge that carries snow."""
    band = max(2, int(rng.uniform(0.25, 0.6) * ppm))
    rgb[:band] = jitter(rng, (170, 165, 155), 50)
    rgb[band - 1 : band] = (rgb[band - 1 : band] * 0.5).astype(np.uint8)
    aux[: max(1, band // 2)] = SNOW_MAX
