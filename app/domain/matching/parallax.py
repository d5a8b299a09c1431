"""Metric offset between a query camera and a matched map camera, from the matches.

A fix's error is mostly the offset between the query camera and the map camera whose
position it reports (another lane, a few metres to the side), and the error models can
only treat it as noise. The verified matches know more: the essential matrix of the
two views (calibrated, level pinhole cameras) gives their rotation and the direction of
the baseline, and the points below the horizon, if most lie on the road at the known
camera height ``h`` below the map camera, fix its length. Triangulated with a unit
baseline, those points sit at a median height ``y_u`` below the camera; the baseline
is then ``h / y_u`` metres.

Returns the query camera's centre in the map camera's frame: ``lateral`` to the left,
``forward`` along its axis (metres), and the yaw between them. The map image's stored
position also carries that traversal's map misalignment, which no image shows.

Not on the query path yet: ``bench/lane_offset.py`` measures it against stored
positions (docs/error_models.md). It needs the bundle's camera (simulated maps have
it; imported real traversals without intrinsics do not).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ["GroundCamera", "RelativeOffset", "relative_offset"]

MIN_POINTS = 8
MIN_GROUND_POINTS = 5
HORIZON_MARGIN_PX = 15.0  # rows this far below the principal point may be road
MIN_PARALLAX_PX = 1.0  # 90 % of a rotation-only fit within this: no baseline


@dataclass(frozen=True, slots=True)
class GroundCamera:
    """A level pinhole camera: focal length, principal point, height above the ground."""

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

    @property
    def K(self) -> npt.NDArray[np.float64]:
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class RelativeOffset:
    """Query camera centre in the map camera's frame: metres to its left (``lateral``)
    and ahead (``forward``); ``yaw`` (rad, left positive) of the query relative to the
    map camera; ``n_ground`` points fixed the scale (0: no parallax, offset ~0)."""

    lateral: float
    forward: float
    yaw: float
    n_ground: int


def relative_offset(
    query_pts: npt.ArrayLike,
    map_pts: npt.ArrayLike,
    camera: GroundCamera,
    min_ground: int = MIN_GROUND_POINTS,
) -> RelativeOffset | None:
    """The offset from verified correspondences (M, 2) <-> (M, 2) in pixels, or None
    when the essential matrix or the scale cannot be had (too few points, too few of
    them below the horizon in front of both cameras)."""
    q = np.asarray(query_pts, dtype=np.float64).reshape(-1, 2)
    m = np.asarray(map_pts, dtype=np.float64).reshape(-1, 2)
    if q.shape != m.shape:
        raise ValueError(f"point sets differ in shape: {q.shape} vs {m.shape}")
    if len(q) < MIN_POINTS:
        return None
    K = camera.K
    try:
        rotation_only = _rotation_only(q, m, K)
        if rotation_only is not None:  # no baseline to measure: the cameras coincide
            return RelativeOffset(0.0, 0.0, _yaw(rotation_only), 0)
        E, mask = cv2.findEssentialMat(m, q, K, cv2.RANSAC, 0.999, 1.0)
        if E is None or E.shape != (3, 3):
            return None
        _, R_cv, t, pose_mask = cv2.recoverPose(E, m, q, K, mask=mask)
    except cv2.error:
        return None
    R = np.asarray(R_cv, dtype=np.float64)
    yaw = _yaw(R)
    good = pose_mask.reshape(-1) > 0
    P_map = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_query = K @ np.hstack([R, t])
    X = cv2.triangulatePoints(P_map, P_query, m[good].T, q[good].T)
    X = (X[:3] / X[3]).T  # unit baseline, map camera frame (x right, y down, z ahead)
    ground = (m[good][:, 1] > camera.cy + HORIZON_MARGIN_PX) & (X[:, 2] > 0) & (X[:, 1] > 0)
    if int(ground.sum()) < min_ground:
        return None
    scale = camera.height_m / float(np.median(X[ground, 1]))
    centre = (-R.T @ t).reshape(3) * scale
    return RelativeOffset(float(-centre[0]), float(centre[2]), yaw, int(ground.sum()))


def _yaw(R: npt.NDArray[np.float64]) -> float:
    """Yaw (left positive) of the query camera for x_query = R x_map (+ t)."""
    return float(np.arctan2(-R[2, 0], R[0, 0]))


def _rotation_only(
    q: npt.NDArray[np.float64], m: npt.NDArray[np.float64], K: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64] | None:
    """The rotation R when a pure rotation (the infinite homography K R K^-1) explains
    90 % of the matches to within MIN_PARALLAX_PX, else None (the near points, on the
    road, are the ones a baseline moves: a median would miss them)."""
    H, _ = cv2.findHomography(m, q, cv2.RANSAC, 1.0)
    if H is None:
        return None
    h = H @ np.hstack([m, np.ones((len(m), 1))]).T
    if float(np.quantile(np.linalg.norm(q - (h[:2] / h[2]).T, axis=1), 0.9)) >= MIN_PARALLAX_PX:
        return None
    M = np.linalg.inv(K) @ H @ K
    u, _, vt = np.linalg.svd(M)  # nearest rotation
    R = u @ vt
    return R if np.linalg.det(R) > 0 else None
