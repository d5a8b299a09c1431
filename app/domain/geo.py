"""Geodetic <-> local east-north-up conversions (WGS84) and track geometry."""

from __future__ import annotations

import numpy as np

from app.domain.types import FloatArray

_A = 6378137.0  # WGS84 semi-major axis (m)
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def _ecef(lat: FloatArray, lon: FloatArray, alt: FloatArray) -> FloatArray:
    lat_r, lon_r = np.radians(lat), np.radians(lon)
    n = _A / np.sqrt(1.0 - _E2 * np.sin(lat_r) ** 2)
    x = (n + alt) * np.cos(lat_r) * np.cos(lon_r)
    y = (n + alt) * np.cos(lat_r) * np.sin(lon_r)
    z = (n * (1.0 - _E2) + alt) * np.sin(lat_r)
    return np.stack([x, y, z], axis=-1)


def _enu_basis(lat0: float, lon0: float) -> FloatArray:
    la, lo = np.radians(lat0), np.radians(lon0)
    east = np.array([-np.sin(lo), np.cos(lo), 0.0])
    north = np.array([-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)])
    up = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    return np.stack([east, north, up])


def geodetic_to_enu(
    lat: FloatArray, lon: FloatArray, origin: tuple[float, float, float]
) -> FloatArray:
    """Local east/north metres (m, 2) of WGS84 points around ``origin`` = (lat, lon, alt)."""
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    ref = _ecef(np.array(origin[0]), np.array(origin[1]), np.array(origin[2]))
    pts = _ecef(lat, lon, np.full_like(lat, origin[2]))
    enu = (pts - ref) @ _enu_basis(origin[0], origin[1]).T
    return np.asarray(enu[..., :2])


def enu_to_geodetic(
    east: FloatArray, north: FloatArray, origin: tuple[float, float, float]
) -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`geodetic_to_enu` on the origin's altitude (Bowring iteration)."""
    e = np.asarray(east, dtype=np.float64)
    n = np.asarray(north, dtype=np.float64)
    ref = _ecef(np.array(origin[0]), np.array(origin[1]), np.array(origin[2]))
    basis = _enu_basis(origin[0], origin[1])
    xyz = ref + np.stack([e, n, np.zeros_like(e)], axis=-1) @ basis
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    for _ in range(5):  # converges to < 1e-12 rad in 3 iterations near the surface
        nr = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - nr
        lat = np.arctan2(z, p * (1.0 - _E2 * nr / (nr + alt)))
    return np.degrees(lat), np.degrees(lon)


def track_headings(xy: FloatArray) -> FloatArray:
    """Direction of travel (rad, CCW from +x) by central differences; ends one-sided.

    Repeated positions (a stationary vehicle) take the heading of the nearest move.
    """
    xy = np.asarray(xy, dtype=np.float64)
    n = xy.shape[0]
    if n < 2:
        return np.zeros(n)
    d = np.empty_like(xy)
    d[1:-1] = xy[2:] - xy[:-2]
    d[0] = xy[1] - xy[0]
    d[-1] = xy[-1] - xy[-2]
    moving = np.hypot(d[:, 0], d[:, 1]) > 1e-9
    if not moving.any():
        return np.zeros(n)
    idx = np.flatnonzero(moving)
    nearest = idx[np.clip(np.searchsorted(idx, np.arange(n)), 0, idx.size - 1)]
    d = d[nearest]
    return np.asarray(np.arctan2(d[:, 1], d[:, 0]))


def track_distance(xy: FloatArray) -> FloatArray:
    """Cumulative distance along a track (m), starting at 0."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape[0] == 0:
        return np.zeros(0)
    steps = np.hypot(*np.diff(xy, axis=0).T) if xy.shape[0] > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(steps)])
