"""OpenCV SIFT with CLAHE contrast equalisation: the weight-free fallback extractor.

CLAHE (contrast-limited adaptive histogram equalisation) lifts the dark, low-contrast
night images enough for the DoG detector to fire; descriptors are RootSIFT (L1
normalise, square root), which is unit-L2 and compares by dot product like XFeat's,
so the same cosine-threshold matcher serves both.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from app.domain.features.base import F32, LocalFeatureSet, sort_by_score

SIFT_DESCRIPTOR_DIM = 128


class SiftLocalFeatures:
    """SIFT keypoints on a CLAHE-equalised image, RootSIFT descriptors.

    Parameters
    ----------
    max_keypoints
        Default number kept, strongest DoG response first.
    clahe_clip, clahe_grid
        CLAHE clip limit and tile grid (tiles per side).
    contrast_threshold
        SIFT's DoG contrast threshold; below OpenCV's 0.04 so dim scenes keep points.
    """

    name = "sift"
    descriptor_dim = SIFT_DESCRIPTOR_DIM
    has_dense = False  # global descriptors aggregate the keypoints (preset "keypoints")

    def __init__(
        self,
        max_keypoints: int = 512,
        clahe_clip: float = 2.0,
        clahe_grid: int = 8,
        contrast_threshold: float = 0.02,
    ) -> None:
        self.max_keypoints = int(max_keypoints)
        self._clahe = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(clahe_grid, clahe_grid))
        self._contrast_threshold = contrast_threshold
        self._local = threading.local()  # cv2 SIFT objects are not shared across threads

    def _sift(self, k: int) -> cv2.SIFT:
        cache = self._local.__dict__.setdefault("sift", {})
        if k not in cache:
            cache[k] = cv2.SIFT_create(  # type: ignore[attr-defined]  # exists at runtime, missing from cv2 stubs
                nfeatures=k, contrastThreshold=self._contrast_threshold
            )
        return cache[k]

    def extract(
        self, image: F32, max_keypoints: int | None = None, dense: bool = False
    ) -> LocalFeatureSet:
        """Extract from a (H, W) float32 grey image in [0, 1] (``dense`` is ignored)."""
        if image.ndim != 2:
            raise ValueError(f"image must be (H, W) grey, got {image.shape}")
        h, w = image.shape
        k = int(max_keypoints or self.max_keypoints)
        u8 = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        kps, desc = self._sift(k).detectAndCompute(self._clahe.apply(u8), None)
        if desc is None or len(kps) == 0:
            return LocalFeatureSet.empty(self.descriptor_dim, (w, h))
        pts = np.array([kp.pt for kp in kps], dtype=np.float32)
        resp = np.array([kp.response for kp in kps], dtype=np.float32)
        feats = sort_by_score(pts, root_sift(desc), resp, (w, h))
        return feats.top(k)  # SIFT may return a few extra on response ties


def root_sift(desc: np.ndarray, eps: float = 1e-7) -> F32:
    """RootSIFT (Arandjelović & Zisserman 2012): sqrt(d / |d|_1), unit L2 per row.

    Parameters
    ----------
    desc : (N, 128)
        Non-negative SIFT descriptors.
    """
    d = np.maximum(np.asarray(desc, dtype=np.float32), 0.0)
    d /= d.sum(axis=1, keepdims=True) + eps
    return np.sqrt(d)
