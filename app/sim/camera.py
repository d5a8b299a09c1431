"""The simulated camera and the kinds of pixel a frame is made of."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from app.domain.types import FloatArray

SKY, GROUND, SURFACE = 0, 1, 2


@dataclass(frozen=True, slots=True)
class Camera:
    """Pinhole camera looking along the vehicle heading, level, ``height_m`` above ground."""

    width: int = 640
    height: int = 480
    fx: float = 500.0
    fy: float = 500.0
    cx: float = 320.0
    cy: float = 240.0
    height_m: float = 1.5
    max_range: float = 160.0

    def manifest(self) -> dict[str, float]:
        """The intrinsics as stored in the bundle manifest."""
        return {k: float(v) for k, v in asdict(self).items() if k != "max_range"}

    def slopes(self) -> FloatArray:
        """Lateral slope (left positive) of each column's ray per metre of depth: (w,)."""
        return np.asarray((self.cx - (np.arange(self.width) + 0.5)) / self.fx, dtype=np.float64)
