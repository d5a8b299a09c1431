"""Where a filter's heading and speed come from when it starts.

A position fix observes neither. With the heading of the matched map image (every
fix credloc computes itself) the filter starts from that heading and the preset's
speed prior (``InitialPrior``). A client that sends its own fixes may have no heading;
a constant guess (0 rad with the preset's 0.3 rad spread) then sends the filter off
at 10 m/s in a direction it is sure of and has no reason to believe. Instead:

- until the fixes have moved, the heading is *unknown*: :func:`unknown_motion` (heading
  spread pi, speed centred on zero with the prior's root-mean-square spread, so the
  filter does not drift in any one direction), and each fix restarts the filter from
  itself (the posterior is that fix, nothing fused yet);
- once the displacement from the first such fix is significant (its chi-square
  statistic against the two fixes' covariance above the ``level`` quantile),
  :func:`motion_between` gives the heading and speed of that displacement with their
  first-order covariance (two-point differencing), and the filter starts from there.

Only the white part of each fix is used: the persistent share of the error is common
to both fixes and cancels in their difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from app.domain.filters.config import InitialPrior
from app.domain.types import FloatArray, Measurement

__all__ = ["START_LEVEL", "Anchor", "StartMotion", "motion_between", "unknown_motion"]

START_LEVEL = 0.99  # the displacement must be significant at this level


@dataclass(frozen=True, slots=True)
class StartMotion:
    """Heading (rad, map frame) and speed (m/s) with standard deviations, as the start
    of a filter's state in place of ``InitialPrior``'s."""

    heading: float
    heading_std: float
    speed: float
    speed_std: float

    def __post_init__(self) -> None:
        for name in ("heading", "heading_std", "speed", "speed_std"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if self.heading_std <= 0 or self.speed_std <= 0:
            raise ValueError("heading_std and speed_std must be > 0")


@dataclass(frozen=True, slots=True)
class Anchor:
    """The first fix of a start without a heading: time, white position and covariance."""

    timestamp: float
    position: FloatArray
    cov: FloatArray

    @classmethod
    def of(cls, fix: Measurement) -> Anchor:
        white = fix.white()
        return cls(fix.timestamp, white.position - white.error.mean, white.error.cov)

    def to_dict(self) -> dict[str, object]:
        return {
            "timestamp": float(self.timestamp),
            "position": [float(v) for v in self.position],
            "cov": np.asarray(self.cov, dtype=float).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> Anchor:
        position = np.asarray(d["position"], dtype=float).reshape(2)
        cov = np.asarray(d["cov"], dtype=float).reshape(2, 2)
        return cls(float(d["timestamp"]), position, cov)  # type: ignore[arg-type]


def unknown_motion(prior: InitialPrior) -> StartMotion:
    """Heading unknown: spread pi; speed zero-mean with the prior's rms speed as spread."""
    return StartMotion(0.0, math.pi, 0.0, math.hypot(prior.speed_mean, prior.speed_std))


def motion_between(
    anchor: Anchor,
    fix: Measurement,
    yaw_rate_std: float,
    accel_std: float = 0.0,
    level: float = START_LEVEL,
) -> StartMotion | None:
    """Heading and speed from the displacement anchor -> fix, or None while it is not
    significant (or no time has passed).

    With d = z - z_a, C = R_a + R (white parts) and dt > 0: heading atan2(d_y, d_x),
    var = n^T C n / |d|^2 (n the unit normal to d); speed |d| / dt, var =
    u^T C u / dt^2 (u = d / |d|). The chord gives the heading and speed halfway through
    the interval, the filter starts at its end: the heading var adds
    (yaw_rate_std dt / 2)^2 and the speed var (accel_std dt / 2)^2 (the preset's yaw
    rate prior and longitudinal acceleration noise).
    """
    dt = float(fix.timestamp) - float(anchor.timestamp)
    if not dt > 0.0:
        return None
    now = Anchor.of(fix)
    d = now.position - anchor.position
    C = anchor.cov + now.cov
    if float(d @ np.linalg.solve(C, d)) <= chi2.ppf(level, 2):
        return None
    dist = float(np.hypot(d[0], d[1]))
    u = d / dist
    n = np.array([-u[1], u[0]])
    heading_var = float(n @ C @ n) / dist**2 + (yaw_rate_std * dt / 2.0) ** 2
    speed_var = float(u @ C @ u) / dt**2 + (accel_std * dt / 2.0) ** 2
    return StartMotion(
        math.atan2(d[1], d[0]), math.sqrt(heading_var), dist / dt, math.sqrt(speed_var)
    )
