"""Metric lateral offset between two views of a road from ground-plane parallax.

The error of a fix is mostly the offset between the query camera and the matched map
camera (another lane, a few metres to the side), and the error models can only treat
it as noise. With a level pinhole camera at a known height ``h`` above a flat ground,
the verified matches on the ground say how far to the side the query was. For a
ground point at depth Z in the map camera (image row ``y_m = cy + f h / Z``), a query
camera offset by ``t`` to the left and ``l`` forward and turned by a small yaw
``delta`` sees it shifted horizontally by

    x_q - x_m ~ f delta (1 + (x_m - cx)^2 / f^2) + t (y_m - cy) / h
                + l (x_m - cx)(y_m - cy) / (f h)

(first order in delta, t / Z and l / Z, plus the t l / Z^2 term, whose coefficient is
one more unknown, so the fit stays linear; image x to the right). On exact projections
the lateral offset comes back within 0.05 m with a forward offset of 0.5 m and a yaw
of 0.08 rad (tests); the forward one absorbs the yaw-lateral interaction. So a linear fit of the
horizontal disparity of the inliers below the horizon on ``(y_m - cy) / h`` gives the
lateral offset ``t`` in metres, whatever the yaw. Points below the horizon that are
not on the ground (a wall's foot, a car) break the model: the fit is robust (Huber
IRLS) and reports its residual scale.

Not used on the query path yet: ``bench/lane_offset.py`` measures it against the
traversals' positions (docs/error_models.md). It needs the bundle's camera
(simulated maps have it; imported real traversals without intrinsics do not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["GroundCamera", "LateralOffset", "ground_lateral_offset"]

MIN_GROUND_POINTS = 10
HORIZON_MARGIN_PX = 15.0  # rows this far below the principal point count as ground


@dataclass(frozen=True, slots=True)
class GroundCamera:
    """What the fit needs of a level pinhole camera: focal length, principal point, height."""

    f: float
    cx: float
    cy: float
    height_m: float

    @classmethod
    def from_manifest(cls, camera: dict[str, float] | None) -> GroundCamera | None:
        """From a bundle manifest's ``camera`` entry; None when it lacks any of them."""
        if not camera or not all(k in camera for k in ("fx", "cx", "cy", "height_m")):
            return None
        return cls(float(camera["fx"]), float(camera["cx"]), float(camera["cy"]),
                   float(camera["height_m"]))  # fmt: skip


@dataclass(frozen=True, slots=True)
class LateralOffset:
    """Query camera minus map camera, metres to the map camera's left (``lateral``) and
    forward (``forward``, from the same fit, less reliable), the yaw difference (rad),
    the fit's residual scale (px) and the number of ground points used."""

    lateral: float
    forward: float
    yaw: float
    residual_px: float
    n_points: int


def ground_lateral_offset(
    query_pts: npt.ArrayLike,
    map_pts: npt.ArrayLike,
    camera: GroundCamera,
    min_points: int = MIN_GROUND_POINTS,
    margin_px: float = HORIZON_MARGIN_PX,
) -> LateralOffset | None:
    """The offset from verified correspondences (M, 2) <-> (M, 2), or None with fewer
    than ``min_points`` of them below the horizon."""
    q = np.asarray(query_pts, dtype=np.float64).reshape(-1, 2)
    m = np.asarray(map_pts, dtype=np.float64).reshape(-1, 2)
    if q.shape != m.shape:
        raise ValueError(f"point sets differ in shape: {q.shape} vs {m.shape}")
    below = m[:, 1] > camera.cy + margin_px
    if int(below.sum()) < min_points:
        return None
    q, m = q[below], m[below]
    dx = q[:, 0] - m[:, 0]
    row = (m[:, 1] - camera.cy) / camera.height_m
    cross = (m[:, 0] - camera.cx) * (m[:, 1] - camera.cy) / (camera.f * camera.height_m)
    yaw_col = 1.0 + ((m[:, 0] - camera.cx) / camera.f) ** 2
    # second order, t l / Z^2: the lateral shift grows as the query is nearer
    near = (m[:, 1] - camera.cy) ** 2 / (camera.f * camera.height_m**2)
    A = np.stack([yaw_col, row, cross, near], axis=1)
    coef, scale = _huber_fit(A, dx)
    return LateralOffset(
        lateral=float(coef[1]),
        forward=float(coef[2]),
        yaw=float(np.arctan(coef[0] / camera.f)),
        residual_px=scale,
        n_points=len(dx),
    )


def _huber_fit(
    A: npt.NDArray[np.float64], b: npt.NDArray[np.float64], iters: int = 20
) -> tuple[npt.NDArray[np.float64], float]:
    """Least squares with Huber weights (k = 1.5 robust sigmas), scale by the MAD."""
    w: npt.NDArray[np.float64] = np.ones(len(b))
    coef: npt.NDArray[np.float64] = np.zeros(A.shape[1])
    scale = 0.0
    for _ in range(iters):
        coef = np.asarray(np.linalg.lstsq(A * w[:, None], b * w, rcond=None)[0], np.float64)
        r = b - A @ coef
        scale = float(1.4826 * np.median(np.abs(r))) + 1e-9
        w = np.sqrt(np.minimum(1.0, 1.5 * scale / np.maximum(np.abs(r), 1e-12)))
    return coef, scale
