"""CTRV motion model on the state s = [x, y, theta, v, theta_dot] in the map frame.

Metres, radians (counter-clockwise from +x / east), m/s and rad/s. The functions are
vectorised over sigma points: a state array is (5,) or (N, 5). ``state_residual``,
``state_mean`` and ``state_add`` are the heading-aware callables the sigma-point and
mixture code take (filterpy's ``residual_x`` / ``x_mean_fn`` / ``state_add``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

STATE_DIM = 5
X, Y, HEADING, SPEED, YAW_RATE = range(STATE_DIM)
STATE_NAMES = ("x", "y", "heading", "speed", "yaw_rate")

_TWO_PI = 2.0 * math.pi


def _wrap(a: FloatArray) -> FloatArray:
    return (a + math.pi) % _TWO_PI - math.pi


def ctrv_transition(states: npt.ArrayLike, dt: float) -> FloatArray:
    """Propagate states over ``dt`` at constant speed and turn rate.

    The arc is written with a sinc so the straight line (theta_dot -> 0) is the same
    formula, without a threshold or a division by theta_dot::

        d = v dt sinc(theta_dot dt / 2)
        x' = x + d cos(theta + theta_dot dt / 2)
        y' = y + d sin(theta + theta_dot dt / 2)
        theta' = wrap(theta + theta_dot dt)

    which is the usual ``v / theta_dot (sin(theta + theta_dot dt) - sin(theta))`` form.

    Parameters
    ----------
    states : (5,) or (N, 5) states [x, y, theta, v, theta_dot]
    dt : float, seconds (any sign; the filters only pass dt >= 0)

    Returns
    -------
    (5,) or (N, 5) propagated states (a new array).
    """
    s = np.asarray(states, dtype=np.float64)
    theta, v, omega = s[..., HEADING], s[..., SPEED], s[..., YAW_RATE]
    half = 0.5 * omega * dt
    # np.sinc(u) = sin(pi u) / (pi u), defined (and smooth) at 0
    chord = v * dt * np.sinc(half / math.pi)
    out = s.copy()
    out[..., X] += chord * np.cos(theta + half)
    out[..., Y] += chord * np.sin(theta + half)
    out[..., HEADING] = _wrap(theta + omega * dt)
    return out


@dataclass(frozen=True, slots=True)
class ProcessNoise:
    """White-noise accelerations driving the CTRV model.

    Each std is of a piecewise-constant acceleration over the step (the discrete
    white-noise-acceleration model, filterpy's ``Q_discrete_white_noise``): the
    longitudinal one moves (along-track position, v), the yaw one (theta, theta_dot),
    the lateral one only the cross-track position (slip, lane changes, and a
    pedestrian's side steps, which CTRV cannot express).

    Attributes
    ----------
    accel_std : m/s^2, longitudinal acceleration
    yaw_accel_std : rad/s^2, yaw acceleration
    lateral_accel_std : m/s^2, cross-track acceleration
    """

    accel_std: float = 1.0
    yaw_accel_std: float = 0.3
    lateral_accel_std: float = 0.3

    def __post_init__(self) -> None:
        for name in ("accel_std", "yaw_accel_std", "lateral_accel_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")

    def scaled(self, factor: float) -> ProcessNoise:
        """Every acceleration std times ``factor`` (> 0): Q times ``factor ** 2``."""
        if not (math.isfinite(factor) and factor > 0.0):
            raise ValueError(f"noise scale must be finite and > 0, got {factor!r}")
        return ProcessNoise(self.accel_std * factor, self.yaw_accel_std * factor,
                            self.lateral_accel_std * factor)  # fmt: skip

    def Q(self, dt: float, heading: float = 0.0) -> FloatArray:
        """Process noise covariance (5, 5) over ``dt`` for a vehicle heading ``heading``.

        ``Q = sum_k sigma_k^2 g_k g_k^T`` with ``g_a = [dt^2/2 cos, dt^2/2 sin, 0, dt, 0]``,
        ``g_yaw = [0, 0, dt^2/2, 0, dt]`` and ``g_lat = [-dt^2/2 sin, dt^2/2 cos, 0, 0, 0]``.
        """
        h2 = 0.5 * dt * dt
        c, s = math.cos(heading), math.sin(heading)
        g_a = np.array([h2 * c, h2 * s, 0.0, dt, 0.0])
        g_yaw = np.array([0.0, 0.0, h2, 0.0, dt])
        g_lat = np.array([-h2 * s, h2 * c, 0.0, 0.0, 0.0])
        Q = (
            self.accel_std**2 * np.outer(g_a, g_a)
            + self.yaw_accel_std**2 * np.outer(g_yaw, g_yaw)
            + self.lateral_accel_std**2 * np.outer(g_lat, g_lat)
        )
        return np.asarray(0.5 * (Q + Q.T))


PROCESS_NOISE_PRESETS: dict[str, ProcessNoise] = {
    # a car at 5-15 m/s: gentle speed changes, turns of ~0.3 rad/s built up over ~1 s
    "car": ProcessNoise(accel_std=1.0, yaw_accel_std=0.3, lateral_accel_std=0.3),
    # a walker: slow, but turns and side steps at will
    "pedestrian": ProcessNoise(accel_std=0.5, yaw_accel_std=1.0, lateral_accel_std=0.5),
}


def state_residual(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """a - b with the heading difference wrapped to [-pi, pi); (5,) or (N, 5)."""
    d = np.subtract(a, b, dtype=np.float64)
    d[..., HEADING] = _wrap(d[..., HEADING])
    return d


def state_mean(sigmas: npt.ArrayLike, Wm: npt.ArrayLike) -> FloatArray:
    """Weighted mean (5,) of states (N, 5) with the circular mean for the heading.

    ``theta = atan2(sum Wm sin theta_i, sum Wm cos theta_i)``; weights may be negative
    (scaled sigma points), the other components are the plain weighted sum.
    """
    pts = np.asarray(sigmas, dtype=np.float64)
    w = np.asarray(Wm, dtype=np.float64)
    x = w @ pts
    heading = pts[:, HEADING]
    x[HEADING] = math.atan2(float(w @ np.sin(heading)), float(w @ np.cos(heading)))
    return np.asarray(x)


def state_add(x: npt.ArrayLike, dx: npt.ArrayLike) -> FloatArray:
    """x + dx with the heading wrapped; (5,) or (N, 5)."""
    out = np.add(x, dx, dtype=np.float64)
    out[..., HEADING] = _wrap(out[..., HEADING])
    return out


def position_of(state: FloatArray) -> FloatArray:
    """The measurement function h(s) = (x, y): (2,) or (N, 2)."""
    return state[..., :2]


@dataclass(frozen=True, slots=True)
class Odometry:
    """Measured speed and/or yaw rate at ``timestamp``: a linear measurement of v, theta_dot.

    Either reading may be None (not measured); at least one must be given.
    """

    timestamp: float
    speed: float | None = None
    speed_std: float = 0.5
    yaw_rate: float | None = None
    yaw_rate_std: float = 0.05

    def __post_init__(self) -> None:
        if self.speed is None and self.yaw_rate is None:
            raise ValueError("odometry needs a speed or a yaw rate")
        if not math.isfinite(self.timestamp):
            raise ValueError("timestamp must be finite")
        for name in ("speed_std", "yaw_rate_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")

    @property
    def indices(self) -> tuple[int, ...]:
        """State indices measured, in the order of ``z``."""
        return tuple(
            i for i, r in ((SPEED, self.speed), (YAW_RATE, self.yaw_rate)) if r is not None
        )

    def z(self) -> FloatArray:
        """The measurement vector (k,), k = 1 or 2."""
        return np.array([r for r in (self.speed, self.yaw_rate) if r is not None], dtype=float)

    def R(self) -> FloatArray:
        """The measurement noise covariance (k, k)."""
        pairs = ((self.speed, self.speed_std), (self.yaw_rate, self.yaw_rate_std))
        return np.diag([std * std for reading, std in pairs if reading is not None])


def select_states(indices: tuple[int, ...]) -> Callable[[FloatArray], FloatArray]:
    """h(s) = s[..., indices]: a linear measurement function for ``indices``."""
    idx = list(indices)

    def hx(state: FloatArray) -> FloatArray:
        return state[..., idx]

    return hx
