"""Exact mutual-nearest-neighbour matching of one query against many candidates.

With unit descriptors, similarity is the dot product. A pair (i, j) matches when j
is i's nearest map keypoint, i is j's nearest query keypoint, and s_ij > threshold.

The product runs one candidate at a time, float32, over the candidate's valid rows:
S_c = q M_c^T is (Nq, K_c), 4 MB at 1024 x 1024, so it stays in cache while both
reductions (row argmax for the forward direction, column argmax for the reverse)
read it. One batched (C, Nq, K) product writes ~113 MB at 27 candidates and reads it
twice more; measured on the paper crop (1024 query keypoints, 27 candidates, 2 cores)
the per-candidate loop takes ~40 ms against 72-80 ms for the batched float32 or
float16 forms. Float32 is also exact: half precision changed ~1 % of the matches.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from app.domain.matching.base import PairMatches


class MutualNNMatcher:
    """Mutual nearest neighbours with a cosine-similarity floor.

    Parameters
    ----------
    min_similarity
        Matches need s_ij > min_similarity.
    """

    def __init__(self, min_similarity: float = 0.82) -> None:
        self.min_similarity = float(min_similarity)

    @torch.inference_mode()
    def match_batch(
        self, query: torch.Tensor, candidates: torch.Tensor, counts: torch.Tensor
    ) -> list[PairMatches]:
        """Match (Nq, D) against (C, K, D) padded candidates with (C,) valid counts."""
        q = torch.as_tensor(query).to(torch.float32)
        m = torch.as_tensor(candidates)
        sizes = [int(k) for k in torch.as_tensor(counts).tolist()]
        if q.shape[0] == 0:
            return [_empty() for _ in sizes]
        return [self._match_one(q, m[c, :k]) if k else _empty() for c, k in enumerate(sizes)]

    @torch.inference_mode()
    def match_each(
        self, query: torch.Tensor, candidates: Sequence[torch.Tensor]
    ) -> list[PairMatches]:
        """Match (Nq, D) against each (K_c, D) candidate (any K_c, float16 or float32)."""
        q = torch.as_tensor(query).to(torch.float32)
        if q.shape[0] == 0:
            return [_empty() for _ in candidates]
        return [self._match_one(q, m) if m.shape[0] else _empty() for m in candidates]

    def _match_one(self, q: torch.Tensor, m: torch.Tensor) -> PairMatches:
        sim = torch.mm(q, m.to(torch.float32).T)  # (Nq, K)
        best, j = sim.max(dim=1)
        # reverse direction by value: i is j's nearest query keypoint iff s_ij equals
        # column j's maximum (a column argmax is ~35x slower than amax on this layout)
        col = sim.amax(dim=0)
        i = torch.nonzero((best > self.min_similarity) & (best >= col[j])).squeeze(1)
        j = j[i]
        if torch.unique(j).numel() < j.numel():  # exact ties: keep the first i, as argmax
            order = torch.argsort(j * q.shape[0] + i)
            i, j = i[order], j[order]
            first = torch.ones_like(j, dtype=torch.bool)
            first[1:] = j[1:] != j[:-1]
            i, j = i[first], j[first]
            i, order = torch.sort(i)
            j = j[order]
        return PairMatches(i.numpy(), j.numpy(), best[i].numpy())


def _empty() -> PairMatches:
    return PairMatches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


def match_pair(query: np.ndarray, other: np.ndarray, min_similarity: float = 0.82) -> PairMatches:
    """MNN between two descriptor sets (Nq, D) and (K, D), a convenience for tests/tools."""
    cand = torch.as_tensor(np.asarray(other, np.float32))[None]
    counts = torch.tensor([cand.shape[1]])
    q = torch.as_tensor(np.asarray(query, np.float32))
    return MutualNNMatcher(min_similarity).match_batch(q, cand, counts)[0]
