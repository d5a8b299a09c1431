"""The filleted-polygon route: closed, continuous, with the curvature of its fillets."""

from __future__ import annotations

import numpy as np
import pytest

from app.sim.presets import SIM_PRESETS
from app.sim.route import filleted_polygon
from app.sim.world import build_route


@pytest.mark.parametrize("name", ["tiny", "demo", "paper"], ids=["tiny", "demo", "paper"])
def test_route_is_closed_and_continuous(name: str) -> None:
    route = build_route(SIM_PRESETS[name].world)
    x0, y0, h0, _ = route.pose_at(0.0)
    x1, y1, h1, _ = route.pose_at(route.length - 1e-9)
    assert np.hypot(x1 - x0, y1 - y0) < 1e-6
    assert np.isclose(np.cos(h1 - h0), 1.0)
    joins = np.array([p.s0 for p in route.pieces[1:]])
    xa, ya, ha, _ = route.pose_at(joins - 1e-7)
    xb, yb, hb, _ = route.pose_at(joins + 1e-7)
    assert np.max(np.hypot(xb - xa, yb - ya)) < 1e-5
    assert np.max(np.abs(np.angle(np.exp(1j * (hb - ha))))) < 1e-5


@pytest.mark.parametrize(
    ("name", "lo", "hi"), [("demo", 250.0, 350.0), ("paper", 1500.0, 2500.0)], ids=["demo", "paper"]
)
def test_route_lengths(name: str, lo: float, hi: float) -> None:
    assert lo <= build_route(SIM_PRESETS[name].world).length <= hi


def test_curvature_is_that_of_the_fillets() -> None:
    route = filleted_polygon(
        np.array([(0, 0), (50, 0), (50, 30), (0, 30)]), np.array([5.0, 8, 5, 8])
    )
    arcs = [p for p in route.pieces if p.curvature != 0]
    assert sorted(round(1 / p.curvature, 6) for p in arcs) == [5.0, 5.0, 8.0, 8.0]
    assert np.isclose(sum(p.curvature * p.length for p in arcs), 2 * np.pi)  # one full turn


def test_offset_points_project_back() -> None:
    route = build_route(SIM_PRESETS["demo"].world)
    rng = np.random.default_rng(0)
    s = rng.uniform(0, route.length, 50)
    lateral = rng.uniform(-3, 3, 50)
    s_back, lat_back = route.project(route.offset_points(s, lateral), step=0.05)
    ds = np.angle(np.exp(2j * np.pi * (s_back - s) / route.length)) * route.length / (2 * np.pi)
    assert np.max(np.abs(ds)) < 0.3
    assert np.max(np.abs(lat_back - lateral)) < 0.05


def test_overlapping_fillets_are_refused() -> None:
    with pytest.raises(ValueError, match="overlap"):
        filleted_polygon(np.array([(0, 0), (10, 0), (10, 10), (0, 10)]), np.array([8.0] * 4))
