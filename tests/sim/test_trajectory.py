"""Vehicle kinematics: speed limits, frame spacing, and self-consistent ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.types import wrap_angle
from app.sim.presets import SIM_PRESETS
from app.sim.trajectory import DriveStyle, drive
from app.sim.world import build_route


@pytest.fixture(scope="module", params=[-2.5, 1.8], ids=["right-lane", "left-lane"])
def lap(request: pytest.FixtureRequest):
    route = build_route(SIM_PRESETS["demo"].world)
    style = DriveStyle(lateral_m=request.param)
    return route, style, drive(route, style, np.random.default_rng(3))


def test_speed_stays_within_limits(lap) -> None:
    _, style, tr = lap
    assert style.speed_range[0] - 1e-9 <= tr.speed.min()
    assert tr.speed.max() <= style.speed_range[1] + 1e-9
    accel = np.abs(np.diff(tr.speed)) / np.diff(tr.timestamp)
    assert accel.max() < 1.3 * style.accel  # smooth, and no harsher than the style allows


def test_frames_every_metre_with_jitter(lap) -> None:
    route, _, tr = lap
    step = np.hypot(np.diff(tr.x), np.diff(tr.y))
    assert 0.95 < np.median(step) < 1.05
    assert step.min() > 0.3 and step.max() < 1.7
    assert step.std() > 0.1  # jittered, so traversals sample different places
    assert len(tr) > 0.9 * route.length


def test_time_heading_and_yaw_rate_agree_with_motion(lap) -> None:
    _, _, tr = lap
    dt = np.diff(tr.timestamp)
    assert np.all(dt > 0)
    dist = np.hypot(np.diff(tr.x), np.diff(tr.y))
    v_mid = 0.5 * (tr.speed[1:] + tr.speed[:-1])
    np.testing.assert_allclose(dist / dt, v_mid, rtol=0.05)
    motion = np.arctan2(np.diff(tr.y), np.diff(tr.x))
    mid_heading = tr.heading[:-1] + 0.5 * wrap_angle(np.diff(tr.heading))
    assert np.max(np.abs(wrap_angle(motion - mid_heading))) < 0.05
    # the yaw rate integrates to the heading (to trapezoid error at the curves' ends)
    turned = np.unwrap(tr.heading) - tr.heading[0]
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (tr.yaw_rate[1:] + tr.yaw_rate[:-1]) * dt)])
    assert np.max(np.abs(turned - integral)) < 0.15
    assert abs(abs(turned[-1]) - 2 * np.pi) < 0.2  # one lap turns once


def test_vehicle_keeps_its_lane(lap) -> None:
    route, style, tr = lap
    _, lateral = route.project(np.stack([tr.x, tr.y], axis=1), step=0.05)
    assert np.max(np.abs(lateral - style.lateral_m)) <= style.wander_m + 0.05
