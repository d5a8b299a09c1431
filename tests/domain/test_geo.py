from __future__ import annotations

import numpy as np

from app.domain.geo import enu_to_geodetic, geodetic_to_enu, track_distance, track_headings


def test_enu_round_trip(rng: np.random.Generator) -> None:
    origin = (42.44, -76.50, 120.0)
    en = rng.uniform(-5000, 5000, (50, 2))
    lat, lon = enu_to_geodetic(en[:, 0], en[:, 1], origin)
    back = geodetic_to_enu(lat, lon, origin)
    # the ENU plane curves away from the ellipsoid: ~2 mm at 5 km is the tangent-plane error
    np.testing.assert_allclose(back, en, atol=5e-3)


def test_headings_follow_the_track() -> None:
    t = np.linspace(0, np.pi, 50)
    xy = np.stack([np.cos(t), np.sin(t)], axis=1)
    h = track_headings(xy)
    np.testing.assert_allclose(np.cos(h[1:-1]), np.cos(t[1:-1] + np.pi / 2), atol=1e-2)


def test_stationary_points_take_a_neighbour_heading() -> None:
    xy = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [1, 1]], dtype=float)
    h = track_headings(xy)
    assert np.all(np.isfinite(h))
    np.testing.assert_allclose(track_distance(xy), [0, 0, 1, 1, 2])
