"""Imaging conditions: how light, weather and the sensor turn a geometry buffer into a photo.

A :class:`Condition` is a frozen bundle of parameters; :func:`shade` applies it to a
:class:`~app.sim.render.GBuffer`. The four named conditions follow what makes real
multi-condition localisation hard: ``night`` is lit only by the car's low beams, street
lamps and windows, so distant structure vanishes and sensor noise and glare take its
place; ``snow`` whitens horizontal surfaces and flattens contrast; ``rain`` darkens,
wets the road into a mirror and streaks the view. :func:`vary` gives each traversal
its own sun, exposure and white balance.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from app.sim import effects
from app.sim.camera import GROUND, SKY, SURFACE
from app.sim.render import F32, GBuffer

SNOW_WHITE = np.array([0.93, 0.94, 0.97], dtype=np.float32)
WARM = np.array([1.0, 0.78, 0.48], dtype=np.float32)
LAMP_EMIT, LAMP_GAIN = 0.85, 80.0  # emission above LAMP_EMIT is a lamp: 1 + 0.15 * 80 = 13x


@dataclass(frozen=True, slots=True)
class Condition:
    """Parameters of one imaging condition (linear light, 1.0 = white paper in sun)."""

    name: str
    ambient: float = 0.55
    direct: float = 0.6
    sun_elevation: float = 0.7  # rad
    sun_azimuth: float = 0.8  # rad, map frame
    light_rgb: tuple[float, float, float] = (1.0, 0.98, 0.94)
    sky_zenith: tuple[float, float, float] = (0.35, 0.55, 0.92)
    sky_horizon: tuple[float, float, float] = (0.72, 0.82, 0.95)
    visibility_m: float = 900.0
    haze_rgb: tuple[float, float, float] = (0.75, 0.82, 0.92)
    flatten: float = 0.0  # blend towards haze everywhere: lowers texture contrast
    exposure: float = 1.0
    snow_cover: float = 0.0
    wet: float = 0.0
    headlights: float = 0.0
    lamps: float = 0.0
    emission: float = 0.0
    flakes: int = 0
    streaks: int = 0
    read_noise: float = 0.005  # noise sigma = sqrt(read^2 + shot * signal), output units
    shot_noise: float = 0.00005
    blur_sigma: float = 0.5


CONDITIONS: dict[str, Condition] = {
    "sunny": Condition("sunny"),
    "night": Condition(
        "night",
        ambient=0.006,
        direct=0.0,
        light_rgb=(1.0, 0.93, 0.8),
        sky_zenith=(0.01, 0.012, 0.02),
        sky_horizon=(0.07, 0.055, 0.045),
        visibility_m=400.0,
        haze_rgb=(0.03, 0.025, 0.02),
        exposure=2.2,
        headlights=0.7,
        lamps=0.45,
        emission=0.9,
        read_noise=0.045,  # gain turned up in the dark: noisy, and long exposures blur
        shot_noise=0.008,
        blur_sigma=1.5,
    ),
    "snow": Condition(
        "snow",
        ambient=0.95,
        direct=0.0,
        light_rgb=(0.97, 0.98, 1.0),
        sky_zenith=(0.78, 0.8, 0.84),
        sky_horizon=(0.86, 0.87, 0.9),
        visibility_m=140.0,
        haze_rgb=(0.84, 0.85, 0.88),
        flatten=0.28,
        snow_cover=0.95,
        flakes=1800,
        blur_sigma=0.8,
    ),
    "rain": Condition(
        "rain",
        ambient=0.5,
        direct=0.0,
        light_rgb=(0.92, 0.95, 1.0),
        sky_zenith=(0.42, 0.44, 0.48),
        sky_horizon=(0.55, 0.57, 0.6),
        visibility_m=220.0,
        haze_rgb=(0.5, 0.52, 0.55),
        flatten=0.1,
        wet=1.0,
        emission=0.25,
        streaks=450,
        blur_sigma=0.9,
    ),
}


def vary(cond: Condition, rng: np.random.Generator) -> Condition:
    """The same condition at another hour: sun position, exposure, white balance."""
    tint = 1.0 + rng.uniform(-0.04, 0.04, 3)
    return replace(
        cond,
        sun_elevation=float(rng.uniform(0.35, 1.0)),
        sun_azimuth=float(rng.uniform(-np.pi, np.pi)),
        exposure=float(cond.exposure * rng.uniform(0.9, 1.1)),
        light_rgb=tuple(float(c) for c in np.asarray(cond.light_rgb) * tint),  # type: ignore[arg-type]
    )


def shade(g: GBuffer, cond: Condition, rng: np.random.Generator, lamps: np.ndarray) -> np.ndarray:
    """Render the photo: (h, w, 3) uint8 RGB of ``g`` under ``cond``.

    ``lamps`` (n, 3) are street-lamp heads in the map frame; ``rng`` drives only the
    per-frame randomness (noise, flakes, streaks), so a frame is a pure function of
    the buffer, the condition and the generator's seed.
    """
    img = _surface_albedo(g, cond)
    cv2.multiply(img, effects.rgb(_irradiance(g, cond, lamps)), dst=img)
    cv2.multiply(img, (*cond.light_rgb, 0.0), dst=img)
    if cond.emission > 0:
        img += _emission(g, cond.emission)
    top = int(g.camera.cy) + 1  # the sky never reaches below the horizon
    np.copyto(img[:top], _sky(g, cond)[:top], where=(g.kind[:top] == SKY)[..., None])
    if cond.wet > 0:
        img = effects.wet_reflection(img, g, 0.45 * cond.wet)
    _haze(img, g, cond)
    if cond.name == "night":
        img = effects.bloom(img)
    cv2.multiply(img, (cond.exposure,) * 3 + (0.0,), dst=img)
    if cond.flakes:
        img = effects.snowflakes(img, cond.flakes, rng)
    if cond.streaks:
        img = effects.rain_streaks(img, cond.streaks, rng)
    if cond.blur_sigma > 0:
        img = effects.f32(cv2.GaussianBlur(img, (0, 0), cond.blur_sigma))
    return effects.sensor_noise(img, cond.read_noise, cond.shot_noise, rng)


def _emission(g: GBuffer, gain: float) -> F32:
    """Light sources: windows glow up to ``gain``, lamps and headlights (full aux) ~13x more.

    The glow takes a tint from the albedo, so tail lights burn red and lamps white.
    """
    radiance = g.emit + np.maximum(g.emit - np.float32(LAMP_EMIT), 0.0) * np.float32(LAMP_GAIN)
    tint = cv2.add(cv2.multiply(g.albedo, (0.8, 0.8, 0.8, 0.0)), (0.6, 0.6, 0.6, 0.0))
    glow = cv2.transform(radiance[..., None], (gain * WARM).reshape(3, 1))
    return effects.f32(cv2.multiply(glow, tint))


def _surface_albedo(g: GBuffer, cond: Condition) -> F32:
    """A fresh copy of the albedo with snow laid on and wet surfaces darkened."""
    albedo = g.albedo.copy()
    if cond.snow_cover > 0:
        cover = effects.rgb(np.float32(cond.snow_cover) * g.snow)
        white = tuple(float(c) for c in SNOW_WHITE) + (0.0,)
        albedo -= cv2.multiply(cover, cv2.subtract(albedo, white))  # type: ignore[call-overload]
    if cond.wet > 0:
        # wet surfaces are darker (water fills the pores); the road most of all
        keep = np.where(g.kind == GROUND, np.float32(0.55), np.float32(0.8))
        dry = (1.0 - cond.wet * (1.0 - keep)).astype(np.float32)
        cv2.multiply(albedo, effects.rgb(dry), dst=albedo)
    return albedo


def _irradiance(g: GBuffer, cond: Condition, lamps: np.ndarray) -> F32:
    """Light falling on each pixel's surface: sky, sun, headlights and street lamps."""
    light = np.full(g.kind.shape, cond.ambient, dtype=np.float32)
    if cond.direct > 0:
        el, az = cond.sun_elevation, cond.sun_azimuth
        facing = g.nx * np.float32(np.cos(el) * np.cos(az)) + g.ny * np.float32(
            np.cos(el) * np.sin(az)
        )
        sun = np.where(g.kind == SURFACE, np.maximum(facing, 0.0), np.float32(np.sin(el)))
        light += np.float32(cond.direct) * sun
    if cond.headlights > 0 or cond.lamps > 0:
        light += effects.artificial_light(g, cond.headlights, cond.lamps, lamps)
    return light


def _sky(g: GBuffer, cond: Condition) -> F32:
    """Sky colour by row: (h, 1, 3), horizon colour blending up into the zenith colour."""
    h = g.kind.shape[0]
    rows = (np.arange(h, dtype=np.float32) + 0.5)[:, None]
    up = np.clip((g.camera.cy - rows) / g.camera.cy, 0.0, 1.0) ** 0.6
    zen, hor = np.asarray(cond.sky_zenith, np.float32), np.asarray(cond.sky_horizon, np.float32)
    return (hor[None, :] * (1.0 - up) + zen[None, :] * up)[:, None, :].astype(np.float32)


def _haze(img: F32, g: GBuffer, cond: Condition) -> None:
    """Aerial perspective, in place: towards the haze colour with distance and ``flatten``."""
    depth = np.where(g.kind == SKY, np.float32(0.0), np.minimum(g.depth, np.float32(1e4)))
    keep = np.exp(depth * np.float32(-1.0 / cond.visibility_m)) * np.float32(1.0 - cond.flatten)
    keep[g.kind == SKY] = 1.0 - 0.5 * cond.flatten
    haze = (*cond.haze_rgb, 0.0)
    cv2.subtract(img, haze, dst=img)  # type: ignore[call-overload]
    cv2.multiply(img, effects.rgb(keep), dst=img)
    cv2.add(img, haze, dst=img)
