"""Geometric verification: MAGSAC++ fundamental-matrix fit, inliers = n_kpm.

The query and a map image are two uncalibrated views of one static scene, so true
correspondences satisfy x_q^T F x_m = 0 for one fundamental matrix F. MAGSAC++
(cv2.USAC_MAGSAC) marginalises over the noise scale instead of trusting a single
threshold, which keeps inlier counts comparable across day and night images.

Degenerate inputs never raise: fewer than ``min_points`` correspondences, points
collapsed onto a line or a point, or an OpenCV failure all verify to 0 inliers with
a ``reason``.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from app.domain.matching.base import Verification

F32 = npt.NDArray[np.float32]
MIN_POINTS = 8  # the 7-point solver needs 7; one more so the fit is overdetermined


def _reject(n: int, reason: str) -> Verification:
    return Verification(0, np.zeros(n, dtype=bool), reason)


def _spread_ok(pts: F32, min_spread_px: float) -> bool:
    # both singular values of the centred cloud: rules out a point and a line
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred.astype(np.float64), compute_uv=False)
    return bool(sv[-1] / np.sqrt(len(pts)) >= min_spread_px)


class MagsacVerifier:
    """Fundamental matrix by MAGSAC++; ``n_inliers`` is the paper's n_kpm.

    Parameters
    ----------
    threshold_px
        MAGSAC's maximum residual (pixels of the working image).
    confidence, max_iters
        RANSAC stopping rule.
    min_points
        Fewer putative matches than this verify to zero.
    min_spread_px
        Minimum RMS spread of the points along their thinnest axis, in each image.
    """

    def __init__(
        self,
        threshold_px: float = 1.0,
        confidence: float = 0.999,
        max_iters: int = 2000,
        min_points: int = MIN_POINTS,
        min_spread_px: float = 2.0,
    ) -> None:
        self.threshold_px = threshold_px
        self.confidence = confidence
        self.max_iters = max_iters
        self.min_points = max(MIN_POINTS, int(min_points))
        self.min_spread_px = min_spread_px

    def verify(self, query_pts: F32, map_pts: F32) -> Verification:
        """Inliers among correspondences query_pts[i] <-> map_pts[i], both (M, 2)."""
        p = np.ascontiguousarray(query_pts, dtype=np.float32).reshape(-1, 2)
        q = np.ascontiguousarray(map_pts, dtype=np.float32).reshape(-1, 2)
        if p.shape != q.shape:
            raise ValueError(f"point sets differ in shape: {p.shape} vs {q.shape}")
        n = len(p)
        if n < self.min_points:
            return _reject(n, "too_few_points")
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            return _reject(n, "non_finite_points")
        if not (_spread_ok(p, self.min_spread_px) and _spread_ok(q, self.min_spread_px)):
            return _reject(n, "degenerate_points")
        try:
            F, mask = cv2.findFundamentalMat(
                p, q, cv2.USAC_MAGSAC, self.threshold_px, self.confidence, self.max_iters
            )
        except cv2.error:
            return _reject(n, "estimation_failed")
        if F is None or mask is None or F.shape[0] < 3:
            return _reject(n, "no_model")
        inliers = mask.reshape(-1).astype(bool)
        return Verification(int(inliers.sum()), inliers)
