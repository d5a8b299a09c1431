"""Vehicle kinematics: a lap of the route in one lane, and the frames taken along it.

The vehicle keeps a lane (constant lateral offset plus a slow wander), drives at a
speed that varies smoothly between the limits and slows for curves (lateral
acceleration at most ``lat_accel``), and triggers the camera every ``spacing`` metres
of travel with a random jitter, so different traversals sample different places.
Heading comes from the path tangent and yaw rate from ``dtheta/dsigma * v``, so the
ground truth ``(x, y, theta, v, theta_dot)`` is self-consistent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from app.domain.types import FloatArray, wrap_angle
from app.sim.route import Route

DENSE_STEP = 0.1  # metres between samples of the dense path


@dataclass(frozen=True, slots=True)
class DriveStyle:
    """How a traversal is driven: lane, wander, speed limits, camera trigger."""

    lateral_m: float
    wander_m: float = 0.2
    speed_range: tuple[float, float] = (5.0, 15.0)
    lat_accel: float = 2.5
    accel: float = 1.5  # m/s^2, speeding up and braking
    spacing_m: float = 1.0
    jitter_m: float = 0.3


@dataclass(frozen=True)
class Trajectory:
    """True pose and motion at each frame (map frame, SI units), all (n,).

    ``s`` is the centreline arc length of the frame (unwrapped, for layout lookups).
    """

    s: FloatArray
    x: FloatArray
    y: FloatArray
    heading: FloatArray
    speed: FloatArray
    yaw_rate: FloatArray
    timestamp: FloatArray

    def __len__(self) -> int:
        return int(self.s.shape[0])


def _smooth_noise(
    rng: np.random.Generator, t: FloatArray, wavelengths: tuple[float, ...]
) -> FloatArray:
    """A sum of sinusoids with random phases, normalised to [-1, 1]."""
    out = np.zeros_like(t)
    for wl in wavelengths:
        out += np.sin(2 * np.pi * t / (wl * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return out / len(wavelengths)


def _speed_profile(
    rng: np.random.Generator, sigma: FloatArray, curvature: FloatArray, style: DriveStyle
) -> FloatArray:
    """Cruise speed wandering between the limits, capped in curves, with bounded accel."""
    lo, hi = style.speed_range
    base = 0.5 * (lo + hi) + 0.5 * (hi - lo) * _smooth_noise(rng, sigma, (90.0, 230.0, 500.0))
    limit = np.sqrt(style.lat_accel / np.maximum(np.abs(curvature), 1e-6))
    v = np.clip(np.minimum(base, limit), lo, hi)
    v = _accel_limited(v, np.diff(sigma, append=sigma[-1] + DENSE_STEP), style.accel)
    return np.clip(gaussian_filter1d(v, 3.0 / DENSE_STEP, mode="wrap"), lo, hi)


def _accel_limited(v: FloatArray, ds: FloatArray, accel: float) -> FloatArray:
    """Brake early and speed up gently: |dv/dt| <= accel around the closed loop.

    ``v^2`` may change by at most ``2 a ds`` per step; a forward pass limits speeding
    up, a backward pass braking, each run over two laps so the loop closes.
    """
    v2 = (v * v).copy()
    n = len(v2)
    for order in (range(2 * n), range(2 * n - 1, -1, -1)):
        step = 1 if order.step == 1 else -1
        for k in order:
            i, j = k % n, (k - step) % n
            v2[i] = min(v2[i], v2[j] + 2.0 * accel * ds[min(i, j)])
    return np.sqrt(v2)


def drive(
    route: Route, style: DriveStyle, rng: np.random.Generator, max_frames: int | None = None
) -> Trajectory:
    """One lap of ``route`` driven in ``style``; frames every ~``spacing_m`` of travel."""
    s = np.arange(0.0, route.length, DENSE_STEP)
    lateral = style.lateral_m + style.wander_m * _smooth_noise(rng, s, (60.0, 150.0))
    pts = route.offset_points(s, lateral)
    step = np.hypot(*np.diff(pts, axis=0, append=pts[:1]).T)
    sigma = np.concatenate([[0.0], np.cumsum(step)[:-1]])
    delta = np.diff(pts, axis=0, append=pts[:1])
    theta = np.unwrap(np.arctan2(delta[:, 1], delta[:, 0]))
    dtheta = np.gradient(theta, sigma)
    v = _speed_profile(rng, sigma, dtheta, style)
    time = np.concatenate([[0.0], np.cumsum(step / v)[:-1]])
    total = sigma[-1]
    frames = rng.uniform(0.0, style.spacing_m) + np.arange(
        0.0, total - style.spacing_m, style.spacing_m
    )
    frames = np.sort(frames + rng.uniform(-style.jitter_m, style.jitter_m, frames.shape))
    frames = frames[(frames >= 0.0) & (frames < total)]
    if max_frames is not None:
        frames = frames[:max_frames]

    def at(values: FloatArray) -> FloatArray:
        return np.interp(frames, sigma, values)

    return Trajectory(
        s=at(s),
        x=at(pts[:, 0]),
        y=at(pts[:, 1]),
        heading=wrap_angle(at(theta)),
        speed=at(v),
        yaw_rate=at(dtheta * v),
        timestamp=at(time),
    )
