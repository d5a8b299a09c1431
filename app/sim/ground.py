"""The ground as one top-down texture in map coordinates: road, markings, kerb, pavement.

Drawn with OpenCV polylines along offset curves of the route, on asphalt and grass
noise that never repeats (a tiled ground would make different places look alike). The
aux channel holds snow cover: full on pavements and verges, partial on the carriageway
with darker wheel tracks along the lanes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.sim.route import Route
from app.sim.textures import SNOW_MAX, U8

ROAD_HALF = 6.5  # kerb line, metres from the centreline
EDGE_LINE = 5.0  # solid edge marking; the parking strip lies between it and the kerb
PAVEMENT = 9.5  # back of the pavement; facades start here
MARGIN = 70.0


@dataclass(frozen=True)
class GroundFrame:
    """Where the ground texture sits in the map: texel (u, v) = ((x - x0), (y0 - y)) * ppm."""

    x0: float
    y0: float
    ppm: float


@dataclass(frozen=True)
class _Painter:
    """Draws along the route into rasters of the ground frame (sub-pixel, anti-aliased)."""

    route: Route
    frame: GroundFrame
    s: np.ndarray

    def px(self, points: np.ndarray) -> np.ndarray:
        f = self.frame
        uv = np.stack([(points[:, 0] - f.x0) * f.ppm, (f.y0 - points[:, 1]) * f.ppm], axis=1)
        return np.round(uv * 8).astype(np.int32)  # 3 fractional bits for shift=3

    def band(self, img: U8, lateral: float, width: float, colour: tuple[int, ...]) -> None:
        pts = self.px(self.route.offset_points(self.s, np.full_like(self.s, lateral)))
        thick = max(1, int(round(width * self.frame.ppm)))
        cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA, shift=3)

    def line(self, img: U8, s: np.ndarray, lateral: np.ndarray, colour: tuple[int, ...]) -> None:
        thick = max(1, int(round(0.15 * self.frame.ppm)))
        pts = self.px(self.route.offset_points(s, lateral))
        cv2.polylines(img, [pts], False, colour, thick, cv2.LINE_AA, shift=3)


def ground_texture(route: Route, rng: np.random.Generator, ppm: float) -> tuple[U8, GroundFrame]:
    """The (h, w, 4) ground texture covering the route with a margin, and its frame."""
    s = np.arange(0.0, route.length, 0.5)
    centre = route.offset_points(s, 0.0)
    x0, y0 = centre[:, 0].min() - MARGIN, centre[:, 1].max() + MARGIN
    w = int(np.ceil((centre[:, 0].max() + MARGIN - x0) * ppm))
    h = int(np.ceil((y0 - (centre[:, 1].min() - MARGIN)) * ppm))
    paint = _Painter(route, GroundFrame(float(x0), float(y0), ppm), s)
    rgb = _noise_rgb(rng, (h, w), (96, 110, 70), 0.35)  # grass and dirt
    aux = np.full((h, w), SNOW_MAX, dtype=np.uint8)
    for width, colour, amount in (
        (2 * PAVEMENT, (150, 148, 142), 0.18),
        (2 * ROAD_HALF, (78, 78, 80), 0.22),
    ):
        mask = np.zeros((h, w), dtype=np.uint8)
        paint.band(mask, 0.0, width, (255,))
        rgb[mask > 0] = _noise_rgb(rng, (h, w), colour, amount)[mask > 0]
    for side in (-1.0, 1.0):
        paint.band(rgb, side * ROAD_HALF, 0.25, (175, 172, 165))  # kerb stones
        paint.band(rgb, side * EDGE_LINE, 0.15, (225, 225, 215))
    _road_snow(paint, aux)
    _markings(paint, rng, rgb)
    _patches(paint, rng, rgb)
    return np.ascontiguousarray(np.dstack([rgb, aux])), paint.frame


def _noise_rgb(
    rng: np.random.Generator, shape: tuple[int, int], colour: tuple[int, ...], amount: float
) -> U8:
    """Non-repeating two-octave noise in a colour, built in float32 for large rasters."""
    h, w = shape
    out = np.zeros((h, w), dtype=np.float32)
    for cell, amp in ((24.0, 0.6), (4.0, 0.4)):
        gh, gw = int(h / cell) + 2, int(w / cell) + 2
        grid = rng.random((gh, gw), dtype=np.float32)
        size = (int(gw * cell), int(gh * cell))
        out += amp * cv2.resize(grid, size, interpolation=cv2.INTER_LINEAR)[:h, :w]
    gain = 1.0 + amount * (out - 0.5) * 2.0
    rgb = np.asarray(colour, dtype=np.float32)[None, None, :] * gain[..., None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _road_snow(paint: _Painter, aux: U8) -> None:
    """Snow on the carriageway is thinner, and scraped down to slush in the wheel tracks."""
    paint.band(aux, 0.0, 2 * ROAD_HALF - 0.2, (int(SNOW_MAX * 0.8),))
    for lane in (-2.25, 2.25):
        for wheel in (-0.8, 0.8):
            paint.band(aux, lane + wheel, 0.5, (int(SNOW_MAX * 0.45),))


def _markings(paint: _Painter, rng: np.random.Generator, rgb: U8) -> None:
    """Dashed centre line (3 m on, 6 m off), parking-bay ticks, pavement slab joints."""
    length = paint.route.length
    for s0 in np.arange(0.0, length - 3.0, 9.0):
        paint.line(rgb, np.linspace(s0, s0 + 3.0, 4), np.zeros(4), (230, 230, 220))
    for side in (-1.0, 1.0):
        for s0 in np.arange(rng.uniform(0, 6), length, 6.0):
            lat = side * np.array([EDGE_LINE, ROAD_HALF])
            paint.line(rgb, np.array([s0, s0]), lat, (215, 215, 205))
        for s0 in np.arange(0.0, length, 1.5):
            lat = side * np.array([ROAD_HALF + 0.2, PAVEMENT])
            paint.line(rgb, np.array([s0, s0]), lat, (118, 116, 112))


def _patches(paint: _Painter, rng: np.random.Generator, rgb: U8) -> None:
    """Repairs, manhole covers and oil stains: the few distinctive marks a real road has."""
    n = int(paint.route.length / 12)
    s0 = rng.uniform(0, paint.route.length, n)
    lat = rng.uniform(-ROAD_HALF + 0.5, ROAD_HALF - 0.5, n)
    ppm = paint.frame.ppm
    centres = paint.px(paint.route.offset_points(s0, lat))
    for (x, y), kind in zip(centres, rng.integers(0, 3, n), strict=True):
        if kind == 0:
            r = int(0.35 * ppm * 8)
            cv2.circle(rgb, (int(x), int(y)), r, (55, 55, 58), -1, cv2.LINE_AA, shift=3)
            cv2.circle(rgb, (int(x), int(y)), r, (120, 120, 118), 1, cv2.LINE_AA, shift=3)
        else:
            size = rng.uniform(0.5, 2.5, 2) * ppm
            rect = (
                (x / 8.0, y / 8.0),
                (float(size[0]), float(size[1])),
                float(rng.uniform(0, 180)),
            )
            poly = np.round(cv2.boxPoints(rect)).astype(np.int32)
            cv2.fillPoly(rgb, [poly], (62, 62, 64) if kind == 1 else (95, 95, 96), cv2.LINE_AA)
