"""The local-feature contract: a grey working image in, keypoints and descriptors out.

Every extractor (XFeat, SIFT, ...) is a thin adapter behind :class:`LocalFeatures`, so
map building, retrieval (VLAD) and matching never see the third-party model. The
feature set mirrors hloc's on-disk layout (``keypoints``, ``descriptors``, ``scores``,
``image_size``), see :mod:`app.storage.features`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class LocalFeatureSet:
    """Keypoints of one image.

    Attributes
    ----------
    keypoints : (N, 2) float32
        (x, y) pixel coordinates in the working image (see ``image_size``).
    descriptors : (N, D) float16 or float32
        L2-normalised rows, so the dot product is the cosine similarity.
    scores : (N,) float32
        Detector confidence, higher is better; rows are sorted by it, best first.
    image_size : (2,) int64
        (width, height) of the working image the keypoints refer to (hloc order).
    dense : (M, D) float32 or None
        Descriptors on a regular grid over the whole image, when asked for and the
        extractor has them: the input of dense VLAD. Never stored with the map.
    """

    keypoints: F32
    descriptors: npt.NDArray[np.floating]
    scores: F32
    image_size: npt.NDArray[np.int64]
    dense: F32 | None = None

    def __post_init__(self) -> None:
        kp = np.asarray(self.keypoints, dtype=np.float32).reshape(-1, 2)
        desc = np.asarray(self.descriptors)
        if desc.dtype not in (np.float16, np.float32):
            desc = desc.astype(np.float32)
        if desc.ndim != 2 or desc.shape[0] != kp.shape[0]:
            raise ValueError(f"descriptors must be ({kp.shape[0]}, D), got {desc.shape}")
        scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
        if scores.shape[0] != kp.shape[0]:
            raise ValueError(f"scores must be ({kp.shape[0]},), got {scores.shape}")
        size = np.asarray(self.image_size, dtype=np.int64).reshape(-1)
        if size.shape != (2,) or np.any(size <= 0):
            raise ValueError(f"image_size must be (width, height) > 0, got {size}")
        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "descriptors", desc)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "image_size", size)
        if self.dense is not None:
            dense = np.asarray(self.dense, dtype=np.float32)
            if dense.ndim != 2 or dense.shape[1] != desc.shape[1]:
                raise ValueError(f"dense must be (M, {desc.shape[1]}), got {dense.shape}")
            object.__setattr__(self, "dense", dense)

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def descriptor_dim(self) -> int:
        return int(self.descriptors.shape[1])

    @classmethod
    def empty(cls, descriptor_dim: int, image_size: tuple[int, int]) -> LocalFeatureSet:
        """No keypoints (blank, tiny or featureless image)."""
        return cls(
            np.zeros((0, 2), np.float32),
            np.zeros((0, descriptor_dim), np.float32),
            np.zeros(0, np.float32),
            np.asarray(image_size, np.int64),
        )

    def top(self, k: int) -> LocalFeatureSet:
        """The ``k`` highest-scoring keypoints (rows are already sorted by score)."""
        if k >= len(self):
            return self
        return LocalFeatureSet(
            self.keypoints[:k], self.descriptors[:k], self.scores[:k], self.image_size, self.dense
        )

    def with_dtype(self, dtype: np.dtype | type) -> LocalFeatureSet:
        """The same features with descriptors cast to ``dtype`` (storage uses float16)."""
        return LocalFeatureSet(
            self.keypoints, self.descriptors.astype(dtype), self.scores, self.image_size, self.dense
        )


def sort_by_score(
    keypoints: F32,
    descriptors: npt.NDArray[np.floating],
    scores: F32,
    image_size: tuple[int, int],
    dense: F32 | None = None,
) -> LocalFeatureSet:
    """Build a :class:`LocalFeatureSet` with rows ordered best score first."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    size = np.asarray(image_size, np.int64)  # what __post_init__ converts it to anyway
    return LocalFeatureSet(keypoints[order], descriptors[order], scores[order], size, dense)


@runtime_checkable
class LocalFeatures(Protocol):
    """A local-feature extractor.

    ``extract`` takes a float32 grey working image (H, W) in [0, 1] — the output of
    :func:`app.domain.imageio.normalize_image` — and returns at most ``max_keypoints``
    features (the extractor's default when None), best first. With ``dense=True`` an
    extractor that ``has_dense`` also fills ``LocalFeatureSet.dense`` from the same
    forward pass.
    """

    name: str
    descriptor_dim: int
    max_keypoints: int
    has_dense: bool

    def extract(
        self, image: F32, max_keypoints: int | None = None, dense: bool = False
    ) -> LocalFeatureSet: ...
