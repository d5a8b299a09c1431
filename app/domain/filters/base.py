"""The filter contract the services program against (SPF and GSF both satisfy it)."""

from __future__ import annotations

from typing import Protocol, TypeVar

from app.domain.filters.motion import Odometry
from app.domain.filters.start import StartMotion
from app.domain.filters.state import GsfBelief, SpfBelief, Update
from app.domain.types import Measurement

B = TypeVar("B", SpfBelief, GsfBelief)


class Filter(Protocol[B]):
    """Beliefs in, beliefs out: a filter object holds configuration, never session state."""

    def initialize(
        self,
        measurement: Measurement,
        heading: float | None = None,
        start: StartMotion | None = None,
    ) -> B:
        """Belief from the first fix and the heading of its matched map image
        (``heading``, else ``measurement.heading``), or the heading and speed of
        ``start`` (``filters/start.py``: from two fixes' displacement, or unknown)."""
        ...

    def predict(self, belief: B, timestamp: float) -> B:
        """Belief at ``timestamp`` (>= belief.timestamp, else OutOfOrderMeasurement)."""
        ...

    def update(self, belief: B, measurement: Measurement) -> Update:
        """Predict to the fix's time and correct (or restart from the fix when
        ``restart_after`` fixes in a row failed the gate); the Update carries the
        provenance."""
        ...

    def update_odometry(self, belief: B, odometry: Odometry) -> Update:
        """Predict to the reading's time and correct with measured speed / yaw rate."""
        ...
