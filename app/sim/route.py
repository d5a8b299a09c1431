"""A closed driving route: straights joined by circular arcs (filleted polygon corners).

The route is given as the corners of a closed polygon and one fillet radius per
corner; each corner becomes a circular arc tangent to both straights, so the route is
C1 (position and heading continuous) and its curvature is piecewise constant, which
makes the vehicle's yaw rate ``v * kappa`` exact. Arc length ``s`` runs from 0 to
:attr:`Route.length` and wraps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray, Pose2, wrap_angle


@dataclass(frozen=True, slots=True)
class RoutePiece:
    """One straight (``curvature == 0``) or arc of the route, starting at ``s0``."""

    s0: float
    length: float
    x0: float
    y0: float
    heading0: float
    curvature: float


@dataclass(frozen=True)
class Route:
    """Closed route made of :class:`RoutePiece`; evaluate with :meth:`pose_at`."""

    pieces: tuple[RoutePiece, ...]

    @property
    def length(self) -> float:
        last = self.pieces[-1]
        return last.s0 + last.length

    def _starts(self) -> FloatArray:
        return np.array([p.s0 for p in self.pieces])

    def piece_index(self, s: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Index of the piece holding each arc length (wrapped into the loop)."""
        sw = np.mod(np.asarray(s, dtype=np.float64), self.length)
        idx = np.searchsorted(self._starts(), sw, side="right") - 1
        return np.clip(idx, 0, len(self.pieces) - 1).astype(np.int64)

    def pose_at(self, s: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Centreline position, heading and curvature at arc lengths ``s``.

        Returns
        -------
        x, y, heading, curvature : arrays shaped like ``s``
            Heading in radians counter-clockwise from +x, not wrapped; curvature in
            1/m, positive for left turns.
        """
        s_arr = np.asarray(s, dtype=np.float64)
        sw = np.mod(s_arr, self.length)
        idx = self.piece_index(sw)
        table = np.array(
            [(p.s0, p.x0, p.y0, p.heading0, p.curvature) for p in self.pieces], dtype=np.float64
        )
        s0, x0, y0, h0, k = (table[idx, j] for j in range(5))
        u = sw - s0
        heading = h0 + k * u
        straight = np.abs(k) < 1e-12
        safe_k = np.where(straight, 1.0, k)
        # arc: p(u) = p0 + (sin h - sin h0, cos h0 - cos h) / k; the limit k -> 0 is the line
        x = np.where(straight, x0 + u * np.cos(h0), x0 + (np.sin(heading) - np.sin(h0)) / safe_k)
        y = np.where(straight, y0 + u * np.sin(h0), y0 + (np.cos(h0) - np.cos(heading)) / safe_k)
        return x, y, heading, k

    def offset_points(self, s: npt.ArrayLike, lateral: npt.ArrayLike) -> FloatArray:
        """Points ``lateral`` metres left of the centreline at ``s``: (n, 2)."""
        x, y, h, _ = self.pose_at(s)
        lat = np.asarray(lateral, dtype=np.float64)
        return np.stack([x - lat * np.sin(h), y + lat * np.cos(h)], axis=-1)

    def camera_pose(self, s: float, lateral: float = 0.0) -> Pose2:
        """The pose ``lateral`` metres left of the centreline at ``s``, facing along it."""
        x, y, h, _ = self.pose_at(s)
        return Pose2(
            float(x - lateral * np.sin(h)), float(y + lateral * np.cos(h)), float(wrap_angle(h))
        )

    def project(self, points: FloatArray, step: float = 0.25) -> tuple[FloatArray, FloatArray]:
        """Nearest centreline arc length and signed lateral offset of (n, 2) points.

        Brute force against the centreline sampled every ``step`` metres, refined by
        the local tangent; exact enough (well under ``step``) for tests and layout.
        """
        s_grid = np.arange(0.0, self.length, step)
        x, y, h, _ = self.pose_at(s_grid)
        pts = np.atleast_2d(points)
        d2 = (pts[:, None, 0] - x[None]) ** 2 + (pts[:, None, 1] - y[None]) ** 2
        j = np.argmin(d2, axis=1)
        dx, dy = pts[:, 0] - x[j], pts[:, 1] - y[j]
        along = dx * np.cos(h[j]) + dy * np.sin(h[j])
        lateral = -dx * np.sin(h[j]) + dy * np.cos(h[j])
        return np.mod(s_grid[j] + along, self.length), lateral


def filleted_polygon(corners: FloatArray, radii: FloatArray) -> Route:
    """Route around a closed polygon whose corners are rounded with the given radii.

    Parameters
    ----------
    corners : (n, 2)
        Polygon corners in driving order (the last joins the first).
    radii : (n,)
        Fillet radius at each corner; the tangent length ``R tan(|phi| / 2)`` of
        neighbouring corners must fit on the edge between them.
    """
    pts = np.asarray(corners, dtype=np.float64)
    rad = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(pts),))
    n = len(pts)
    d = np.roll(pts, -1, axis=0) - pts  # edge i runs from corner i to corner i+1
    edge_len = np.hypot(d[:, 0], d[:, 1])
    edge_dir = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))  # continuous heading along the loop
    turn = np.angle(np.exp(1j * (edge_dir - np.roll(edge_dir, 1))))  # at corner i
    tangent = rad * np.tan(np.abs(turn) / 2.0)
    pieces: list[RoutePiece] = []
    s = 0.0
    for i in range(n):
        # straight along edge i from the end of corner i's arc to the start of corner i+1's
        j = (i + 1) % n
        straight = edge_len[i] - tangent[i] - tangent[j]
        if straight < 0:
            raise ValueError(f"fillets at corners {i} and {j} overlap on edge {i}")
        start = pts[i] + tangent[i] * np.array([np.cos(edge_dir[i]), np.sin(edge_dir[i])])
        x0, y0 = float(start[0]), float(start[1])
        pieces.append(RoutePiece(s, float(straight), x0, y0, float(edge_dir[i]), 0.0))
        s += straight
        arc_start = start + straight * np.array([np.cos(edge_dir[i]), np.sin(edge_dir[i])])
        arc_len = rad[j] * abs(turn[j])
        if arc_len > 0:
            k = np.sign(turn[j]) / rad[j]
            x1, y1 = float(arc_start[0]), float(arc_start[1])
            pieces.append(RoutePiece(s, float(arc_len), x1, y1, float(edge_dir[i]), float(k)))
            s += arc_len
    return Route(tuple(p for p in pieces if p.length > 1e-9))
