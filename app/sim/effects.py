"""Image-space effects of the conditions: lights, reflections, glare, weather, sensor.

All work on float32 linear images (h, w, 3) and the frame's :class:`GBuffer`; every
random draw comes from the generator passed in, so frames stay reproducible.
"""

from __future__ import annotations

from typing import cast

import cv2
import numpy as np

from app.sim.camera import GROUND, SKY
from app.sim.render import F32, GBuffer

HEADLIGHT_Z = 0.7  # lamp height above ground (m)
HEADLIGHT_AHEAD = 1.5  # lamps ahead of the camera (m)
LAMP_REACH = 90.0


def f32(x: object) -> F32:
    """An OpenCV result as the float32 array it is (the cv2 stubs say ``Mat | ndarray``)."""
    return cast(F32, x)


def rgb(x: F32) -> F32:
    """A (h, w) float32 plane repeated into 3 channels (cv2 multiplies those fastest)."""
    return f32(cv2.cvtColor(np.ascontiguousarray(x, dtype=np.float32), cv2.COLOR_GRAY2RGB))


def artificial_light(g: GBuffer, headlights: float, lamps_gain: float, lamps: np.ndarray) -> F32:
    """Irradiance from the car's low beams and the street lamps, (h, w).

    Worked out on every second pixel and upsampled: the light varies slowly over a
    surface, and this is the costliest part of a night frame.
    """
    h, w = g.kind.shape
    x, y, z = camera_points(g, step=2)
    light = np.zeros(x.shape, dtype=np.float32)
    if headlights > 0:
        light += np.float32(headlights) * headlight(x, y, z)
    if lamps_gain > 0 and len(lamps):
        light += np.float32(lamps_gain) * lamp_light(x, y, z, g, lamps)
    return f32(cv2.resize(light, (w, h), interpolation=cv2.INTER_LINEAR))


def camera_points(g: GBuffer, step: int = 1) -> tuple[F32, F32, F32]:
    """Camera-frame coordinates of (every ``step``-th) pixel's point: forward, left, up (m)."""
    cam = g.camera
    kind, depth, z = g.kind[::step, ::step], g.depth[::step, ::step], g.z[::step, ::step]
    slopes = (cam.cx - (np.arange(0, cam.width, step) + 0.5)) / cam.fx
    fwd = np.where(kind == SKY, np.float32(1e4), depth)
    left = fwd * slopes.astype(np.float32)[None, :]
    up = np.where(kind == GROUND, np.float32(-cam.height_m), z - np.float32(cam.height_m))
    return fwd, left, up


def headlight(x: F32, y: F32, z: F32) -> F32:
    """Low-beam irradiance: a forward cone, cut off above the lamp height, fading with range."""
    px = x - np.float32(HEADLIGHT_AHEAD)
    pz = z + np.float32(1.5 - HEADLIGHT_Z)
    flat2 = px * px + y * y
    # cone: exp(-(angle / 0.5)^2) with angle ~ atan(|y| / px), via tan^2 to skip arctan
    tan2 = (y * y) / np.maximum(px * px, np.float32(1e-6))
    cone = np.exp(-4.0 * np.minimum(tan2, 25.0))
    tilt = pz / np.sqrt(flat2 + np.float32(1e-6))
    cutoff = np.exp(-np.square(np.maximum(tilt, 0.0) * np.float32(1.0 / 0.035)))
    lit = cone * cutoff / (1.0 + (flat2 + pz * pz) * np.float32(1.0 / 64.0))
    return np.where(px > 0, lit, np.float32(0.0))


def lamp_light(x: F32, y: F32, z: F32, g: GBuffer, lamps: np.ndarray) -> F32:
    """Pools of light under the street lamps within reach of the camera."""
    pose, cam = g.pose, g.camera
    dx, dy = lamps[:, 0] - pose.x, lamps[:, 1] - pose.y
    c, s = np.cos(pose.heading), np.sin(pose.heading)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    near = (lx > -15.0) & (lx < LAMP_REACH) & (np.abs(ly) < 40.0)
    out = np.zeros(x.shape, dtype=np.float32)
    for fx, fy, fz in zip(lx[near], ly[near], lamps[near, 2] - cam.height_m, strict=True):
        d2 = np.square(x - np.float32(fx)) + np.square(y - np.float32(fy))
        d2 += np.square(z - np.float32(fz))
        out += 1.0 / (1.0 + d2 * np.float32(1.0 / 14.0))
    return out


def wet_reflection(img: F32, g: GBuffer, strength: float) -> F32:
    """Mirror the scene in the wet road: ground row v sees row ``2 b - v`` of its column.

    ``b`` is where the column's nearest standing surface meets the ground; for a flat
    mirror that row pairing is exact. The source is blurred (a road is a rough mirror)
    and the mix grows towards grazing angles (Fresnel).
    """
    h, w = g.kind.shape
    base = np.where(np.isfinite(g.base_row), g.base_row, g.camera.cy).astype(np.float32)
    rows = np.arange(h, dtype=np.float32)[:, None]
    src = np.clip(2.0 * base[None, :] - rows, 0.0, h - 1.0)
    half = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    rough = cv2.GaussianBlur(half, (0, 0), sigmaX=0.8, sigmaY=2.5)
    cols = np.broadcast_to((np.arange(w, dtype=np.float32) * 0.5)[None, :], (h, w))
    mirrored = cv2.remap(rough, np.ascontiguousarray(cols), src * 0.5, cv2.INTER_LINEAR)
    fresnel = 0.3 + 0.7 * (1.0 - np.exp(np.minimum(g.depth, 1e3) * np.float32(-1.0 / 25.0)))
    mix = np.where((g.kind == GROUND) & (src < rows), np.float32(strength) * fresnel, 0.0)
    cv2.multiply(mirrored, rgb(mix.astype(np.float32)), dst=mirrored)
    return img + mirrored


def bloom(img: F32, threshold: float = 0.35) -> F32:
    """Glare around bright lights: the excess over ``threshold`` spread at two scales."""
    h, w = img.shape[:2]
    bright = f32(cv2.subtract(img, (threshold,) * 3 + (0.0,)))  # type: ignore[call-overload]
    np.maximum(bright, 0.0, out=bright)
    small = cv2.resize(bright, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    glow = cv2.addWeighted(
        cv2.GaussianBlur(small, (0, 0), 1.5), 0.5, cv2.GaussianBlur(small, (0, 0), 6.0), 1.2, 0.0
    )
    return img + cv2.resize(glow, (w, h), interpolation=cv2.INTER_LINEAR)


def snowflakes(img: F32, n: int, rng: np.random.Generator) -> F32:
    """Falling flakes: many small far ones, a few large blurred near ones."""
    h, w = img.shape[:2]
    alpha = np.zeros((h, w), dtype=np.float32)
    for count, sigma, amp in ((int(n * 0.85), 0.7, 3.0), (int(n * 0.15), 2.2, 14.0)):
        idx = rng.integers(0, h * w, count)
        weight = rng.uniform(0.4, 1.0, count) * amp
        layer = np.bincount(idx, weight, minlength=h * w).astype(np.float32).reshape(h, w)
        alpha += cv2.GaussianBlur(layer, (0, 0), sigmaX=sigma, sigmaY=sigma * 1.6)
    return _blend_towards(img, np.clip(alpha, 0.0, 0.9), 0.95)


def rain_streaks(img: F32, n: int, rng: np.random.Generator) -> F32:
    """Rain: thin slanted bright streaks of random length, slightly blurred."""
    h, w = img.shape[:2]
    tilt = rng.uniform(-0.25, 0.25)
    x0, y0 = rng.uniform(0, w, n), rng.uniform(-40, h, n)
    length = rng.uniform(10, 45, n)
    ends = np.stack([np.stack([x0, y0], 1), np.stack([x0 + tilt * length, y0 + length], 1)], 1)
    layer = np.zeros((h, w), dtype=np.float32)
    cv2.polylines(layer, list(np.round(ends * 8).astype(np.int32)), False, 0.5, 1, cv2.LINE_AA, 3)
    alpha = cv2.GaussianBlur(layer, (0, 0), 0.7) * np.float32(0.6)
    return _blend_towards(img, alpha, 0.8)


def _blend_towards(img: F32, alpha: F32, level: float) -> F32:
    """img * (1 - alpha) + level * alpha, per pixel alpha (h, w)."""
    a3 = cv2.merge([alpha, alpha, alpha])
    lifted = cv2.subtract(img, (level,) * 3 + (0.0,))  # type: ignore[call-overload]
    return f32(img - cv2.multiply(a3, lifted))


def sensor_noise(img: F32, read: float, shot: float, rng: np.random.Generator) -> np.ndarray:
    """Add read noise plus signal-dependent shot noise and quantise to uint8 RGB."""
    h, w = img.shape[:2]
    sigma = np.sqrt(np.float32(read * read) + np.float32(shot) * np.maximum(img[..., 1], 0.0))
    # triangular noise from two uniform bytes: Gaussian enough, and ~10x cheaper to draw;
    # colour noise only where it shows (strong noise), luminance noise elsewhere
    shape = (h, w, 3) if read >= 0.01 else (h, w, 1)
    raw = np.frombuffer(rng.bytes(2 * h * w * shape[2]), dtype=np.uint8).reshape(2, *shape)
    unit = np.add(raw[0], raw[1], dtype=np.float32)
    unit -= np.float32(255.0)
    unit *= (sigma * np.float32(255.0 / 104.5))[..., None]
    out = cv2.multiply(img, (255.0, 255.0, 255.0, 0.0))
    out += unit
    np.maximum(out, 0.0, out=out)  # convertScaleAbs would fold negatives back up
    return cv2.convertScaleAbs(out)
