"""The matching contract: one query against a batch of candidate images.

A :class:`Matcher` turns descriptors into putative correspondences; a
:class:`GeometricVerifier` keeps the ones consistent with one epipolar geometry
(the count of those is ``n_kpm``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
import torch


@dataclass(frozen=True, slots=True)
class PairMatches:
    """Putative correspondences between the query and one candidate.

    Attributes
    ----------
    query_idx, map_idx : (M,) int64
        Row indices into the query's and the candidate's keypoints.
    similarity : (M,) float32
        Descriptor cosine similarity of each match.
    """

    query_idx: npt.NDArray[np.int64]
    map_idx: npt.NDArray[np.int64]
    similarity: npt.NDArray[np.float32]

    def __post_init__(self) -> None:
        n = len(self.query_idx)
        if len(self.map_idx) != n or len(self.similarity) != n:
            raise ValueError("query_idx, map_idx and similarity must have one length")

    def __len__(self) -> int:
        return len(self.query_idx)


class Matcher(Protocol):
    """Match one query against C candidates in one call (padded, or one tensor each).

    ``query`` is (Nq, D); ``candidates`` (C, K, D) padded with zero rows, ``counts``
    (C,) the valid rows of each. Returns one :class:`PairMatches` per candidate.
    """

    def match_batch(
        self, query: torch.Tensor, candidates: torch.Tensor, counts: torch.Tensor
    ) -> list[PairMatches]: ...

    def match_each(
        self, query: torch.Tensor, candidates: Sequence[torch.Tensor]
    ) -> list[PairMatches]:
        """The same against unpadded (K_c, D) candidates, one tensor each."""
        ...


@dataclass(frozen=True, slots=True)
class Verification:
    """Result of geometric verification: ``n_inliers`` and the (M,) inlier mask."""

    n_inliers: int
    inlier_mask: npt.NDArray[np.bool_]
    reason: str | None = None  # why verification gave up ("too_few_points", ...)


class GeometricVerifier(Protocol):
    """Count correspondences (M, 2) <-> (M, 2) consistent with one two-view geometry."""

    def verify(
        self, query_pts: npt.NDArray[np.float32], map_pts: npt.NDArray[np.float32]
    ) -> Verification: ...
