"""Lateral offset from ground-plane parallax, on exactly projected points."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.matching.parallax import GroundCamera, ground_lateral_offset

CAM = GroundCamera(f=500.0, cx=320.0, cy=240.0, height_m=1.5)


def project(points: np.ndarray, left: float, forward: float, yaw: float) -> np.ndarray:
    """Image points of camera-frame points (X right, Y down, Z forward) seen from a camera
    moved ``left`` / ``forward`` metres and turned ``yaw`` rad to the left."""
    p = points - np.array([-left, 0.0, forward])
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * p[:, 0] + s * p[:, 2]  # turning left moves the scene to the right
    z = -s * p[:, 0] + c * p[:, 2]
    return np.stack([CAM.cx + CAM.f * x / z, CAM.cy + CAM.f * p[:, 1] / z], axis=1)


def ground_points(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-8, 8, n), np.full(n, CAM.height_m), rng.uniform(6, 40, n)], 1)


@pytest.mark.parametrize(("left", "forward", "yaw"), [(0.0, 0.0, 0.0), (3.5, 0.4, 0.05),
                                                     (-4.0, -0.5, -0.08), (0.8, 0.0, 0.0)])  # fmt: skip
def test_recovers_the_lateral_offset_of_a_ground_scene(
    left: float, forward: float, yaw: float
) -> None:
    rng = np.random.default_rng(0)
    pts = ground_points(rng, 80)
    est = ground_lateral_offset(project(pts, left, forward, yaw), project(pts, 0, 0, 0), CAM)
    assert est is not None and est.n_points == 80
    assert est.lateral == pytest.approx(left, abs=0.15)
    assert est.yaw == pytest.approx(yaw, abs=0.01)


def test_is_robust_to_points_off_the_ground() -> None:
    rng = np.random.default_rng(1)
    ground = ground_points(rng, 60)
    wall = np.stack([np.full(20, 6.0), rng.uniform(0.2, 1.4, 20), rng.uniform(8, 30, 20)], 1)
    pts = np.vstack([ground, wall])  # a wall's foot below the horizon: not on the ground
    est = ground_lateral_offset(project(pts, 3.0, 0.0, 0.02), project(pts, 0, 0, 0), CAM)
    assert est is not None and est.lateral == pytest.approx(3.0, abs=0.3)


def test_needs_enough_points_below_the_horizon_and_a_camera() -> None:
    sky = np.stack([np.linspace(0, 600, 30), np.full(30, 100.0)], 1)
    assert ground_lateral_offset(sky, sky, CAM) is None
    assert GroundCamera.from_manifest(None) is None
    assert GroundCamera.from_manifest({"fx": 500.0, "cx": 1.0, "cy": 2.0}) is None
    cam = GroundCamera.from_manifest(
        {"fx": 500.0, "fy": 500.0, "cx": 1.0, "cy": 2.0, "height_m": 1.5}
    )
    assert cam == GroundCamera(500.0, 1.0, 2.0, 1.5)
    with pytest.raises(ValueError, match="differ in shape"):
        ground_lateral_offset(sky, sky[:3], CAM)
