"""Starting a filter without a heading: unknown until the fixes have moved."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.domain.filters import FILTER_PRESETS, GaussianSumFilter, GsfConfig, SigmaPointFilter
from app.domain.filters.motion import HEADING, SPEED
from app.domain.filters.start import Anchor, StartMotion, motion_between, unknown_motion
from app.domain.types import Gaussian, Measurement

CAR = FILTER_PRESETS["car"]


def fix(t: float, x: float, y: float, var: float = 1.0, rho: float = 0.0) -> Measurement:
    return Measurement(t, np.array([x, y]), Gaussian(np.zeros(2), np.eye(2) * var),
                       persistent_fraction=rho)  # fmt: skip


def test_no_heading_while_the_displacement_is_within_the_fixes_noise() -> None:
    anchor = Anchor.of(fix(0.0, 0.0, 0.0))
    # |d|^2 / (2 var) = 4.5 < 9.21 (chi-square 2 dof, 99 %)
    assert motion_between(anchor, fix(1.0, 3.0, 0.0), 0.2) is None
    assert motion_between(anchor, fix(0.0, 30.0, 0.0), 0.2) is None  # no time passed
    assert motion_between(anchor, fix(1.0, 5.0, 0.0), 0.2) is not None  # 12.5 > 9.21


def test_heading_and_speed_of_the_displacement() -> None:
    m = motion_between(Anchor.of(fix(0.0, 10.0, 5.0)), fix(2.0, 10.0, 25.0), yaw_rate_std=0.0)
    assert m is not None
    assert m.heading == pytest.approx(math.pi / 2) and m.speed == pytest.approx(10.0)
    # first order: across-track 2 m^2 over 20 m -> sqrt(2) / 20 rad; along 2 m^2 / (2 s)^2
    assert m.heading_std == pytest.approx(math.sqrt(2.0) / 20.0)
    assert m.speed_std == pytest.approx(math.sqrt(2.0) / 2.0)


def test_heading_spread_matches_monte_carlo_and_grows_with_the_turn_rate() -> None:
    rng = np.random.default_rng(0)
    R0, R1 = np.array([[2.0, 0.5], [0.5, 1.0]]), np.array([[1.0, -0.3], [-0.3, 3.0]])
    a = Anchor(0.0, np.zeros(2), R0)
    f = Measurement(1.5, np.array([12.0, 9.0]), Gaussian(np.zeros(2), R1))
    m = motion_between(a, f, yaw_rate_std=0.0)
    assert m is not None
    d = (np.array([12.0, 9.0]) + rng.multivariate_normal(np.zeros(2), R1, 20000)
         - rng.multivariate_normal(np.zeros(2), R0, 20000))  # fmt: skip
    heading = np.arctan2(d[:, 1], d[:, 0])
    speed = np.hypot(d[:, 0], d[:, 1]) / 1.5
    assert heading.std() == pytest.approx(m.heading_std, rel=0.05)
    assert speed.std() == pytest.approx(m.speed_std, rel=0.05)
    turning = motion_between(a, f, yaw_rate_std=0.2)
    assert turning is not None
    assert turning.heading_std == pytest.approx(math.hypot(m.heading_std, 0.2 * 1.5 / 2))


def test_the_persistent_share_cancels_in_the_displacement() -> None:
    # 90 % of each fix's error is common to both: only the white 10 % blurs the chord
    m = motion_between(Anchor.of(fix(0.0, 0.0, 0.0, 4.0, 0.9)), fix(1.0, 3.0, 0.0, 4.0, 0.9), 0.0)
    assert m is not None and m.heading_std == pytest.approx(math.sqrt(0.8) / 3.0)


def test_unknown_motion_does_not_favour_a_direction() -> None:
    u = unknown_motion(CAR.prior)
    assert u.heading_std == pytest.approx(math.pi) and u.speed == 0.0
    assert u.speed_std == pytest.approx(math.hypot(CAR.prior.speed_mean, CAR.prior.speed_std))
    with pytest.raises(ValueError, match="heading_std"):
        StartMotion(0.0, 0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        StartMotion(float("nan"), 1.0, 1.0, 1.0)


@pytest.mark.parametrize("kind", ["spf", "gsf"])
def test_a_filter_starts_from_the_given_motion(kind: str) -> None:
    flt = SigmaPointFilter(CAR) if kind == "spf" else GaussianSumFilter(GsfConfig(spf=CAR))
    start = StartMotion(1.2, 0.05, 7.0, 0.4)
    s = flt.initialize(fix(0.0, 1.0, 2.0), start=start).summary()
    assert s.mean[HEADING] == pytest.approx(1.2) and s.mean[SPEED] == pytest.approx(7.0)
    assert s.cov[HEADING, HEADING] == pytest.approx(0.05**2)
    assert s.cov[SPEED, SPEED] == pytest.approx(0.4**2)


def test_anchor_round_trip() -> None:
    a = Anchor.of(fix(3.5, 1.0, -2.0, 2.0, 0.5))
    b = Anchor.from_dict(a.to_dict())
    assert b.timestamp == 3.5
    np.testing.assert_array_equal(b.position, a.position)
    np.testing.assert_array_equal(b.cov, a.cov)
    np.testing.assert_allclose(b.cov, np.eye(2))  # the white half of 2 m^2


def test_the_speed_spread_covers_acceleration_over_half_the_chord() -> None:
    a, f = Anchor.of(fix(0.0, 0.0, 0.0)), fix(4.0, 0.0, 20.0)
    still, accel = motion_between(a, f, 0.0), motion_between(a, f, 0.0, accel_std=1.5)
    assert still is not None and accel is not None
    assert accel.speed_std == pytest.approx(math.hypot(still.speed_std, 1.5 * 4.0 / 2))
