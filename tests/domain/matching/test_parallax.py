"""The query camera's offset from the matches, on exactly projected points."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.matching.parallax import GroundCamera, relative_offset

CAM = GroundCamera(f=500.0, cx=320.0, cy=240.0, height_m=1.5)


def project(points: np.ndarray, left: float, forward: float, yaw: float) -> np.ndarray:
    """Image points of map-camera-frame points (x right, y down, z ahead) seen from a
    camera moved ``left`` / ``forward`` metres and turned ``yaw`` rad to the left."""
    p = points - np.array([-left, 0.0, forward])
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * p[:, 0] + s * p[:, 2]  # turning left moves the scene to the right
    z = -s * p[:, 0] + c * p[:, 2]
    return np.stack([CAM.cx + CAM.f * x / z, CAM.cy + CAM.f * p[:, 1] / z], axis=1)


def street(rng: np.random.Generator, n_ground: int = 40, n_facade: int = 120) -> np.ndarray:
    """Road points at the camera's height below it, and facades 7-12 m to either side."""
    ground = np.stack([rng.uniform(-5, 5, n_ground), np.full(n_ground, CAM.height_m),
                       rng.uniform(6, 40, n_ground)], 1)  # fmt: skip
    side = rng.choice([-1.0, 1.0], n_facade) * rng.uniform(7, 12, n_facade)
    facade = np.stack([side, rng.uniform(-6, -0.2, n_facade), rng.uniform(8, 60, n_facade)], 1)
    return np.vstack([ground, facade])


@pytest.mark.parametrize(("left", "forward", "yaw"), [(3.5, 0.4, 0.05), (-4.0, -0.5, -0.08),
                                                     (0.8, 0.3, 0.0), (0.0, 0.8, 0.02)])  # fmt: skip
def test_recovers_the_offset_of_the_query_camera(left: float, forward: float, yaw: float) -> None:
    rng = np.random.default_rng(0)
    pts = street(rng)
    est = relative_offset(project(pts, left, forward, yaw), project(pts, 0, 0, 0), CAM)
    assert est is not None and est.n_ground == 40
    assert est.lateral == pytest.approx(left, abs=0.1)
    assert est.forward == pytest.approx(forward, abs=0.1)
    assert est.yaw == pytest.approx(yaw, abs=0.005)


def test_pixel_noise_and_points_off_the_road_keep_it_within_a_lane() -> None:
    rng = np.random.default_rng(1)
    pts = street(rng)
    wall_feet = np.stack([np.full(10, 7.0), rng.uniform(0.5, 1.4, 10), rng.uniform(8, 30, 10)], 1)
    pts = np.vstack([pts, wall_feet])  # below the horizon but not on the road
    q = project(pts, 4.0, 0.3, 0.03) + rng.normal(scale=0.3, size=(len(pts), 2))
    m = project(pts, 0, 0, 0) + rng.normal(scale=0.3, size=(len(pts), 2))
    est = relative_offset(q, m, CAM)
    # noise trades yaw against baseline: within a lane's width, not centimetres
    assert est is not None and est.lateral == pytest.approx(4.0, abs=1.0)


def test_no_baseline_is_no_offset() -> None:
    rng = np.random.default_rng(2)
    pts = street(rng)
    est = relative_offset(project(pts, 0, 0, 0.04), project(pts, 0, 0, 0), CAM)
    assert est is not None and est.n_ground == 0
    assert est.lateral == 0.0 and est.yaw == pytest.approx(0.04, abs=0.005)


def test_needs_points_below_the_horizon_and_a_camera() -> None:
    rng = np.random.default_rng(3)
    facade = street(rng, n_ground=0)
    facade = facade[facade[:, 1] < 0]  # above the horizon only
    assert relative_offset(project(facade, 3, 0, 0), project(facade, 0, 0, 0), CAM) is None
    assert relative_offset(np.zeros((5, 2)), np.zeros((5, 2)), CAM) is None
    with pytest.raises(ValueError, match="differ in shape"):
        relative_offset(np.zeros((9, 2)), np.zeros((8, 2)), CAM)
    assert GroundCamera.from_manifest(None) is None
    assert GroundCamera.from_manifest({"fx": 500.0, "cx": 1.0, "cy": 2.0}) is None
    cam = {"fx": 500.0, "fy": 500.0, "cx": 1.0, "cy": 2.0, "height_m": 1.5}
    assert GroundCamera.from_manifest(cam) == GroundCamera(500.0, 1.0, 2.0, 1.5)
