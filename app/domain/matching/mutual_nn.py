"""Exact mutual-nearest-neighbour matching of one query against many candidates.

With unit descriptors, similarity is the dot product. A pair (i, j) matches when j
is i's nearest map keypoint, i is j's nearest query keypoint, and s_ij > threshold.

The cost is one batched matmul S = q M_c^T over all C candidates, (C, Nq, K), and
a row maximum along its contiguous last axis. The reverse direction never forms the
(C, K, Nq) transpose: it is needed only for the j* that passed the forward test
(typically a few hundred of C*Nq), so those columns are recomputed exactly as one
small (P, D) x (D, Nq) product. The result is identical to full MNN.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from app.domain.matching.base import PairMatches

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


@functools.cache
def resolve_match_dtype(name: str = "auto") -> torch.dtype:
    """The torch dtype of the similarity computation.

    "auto" picks float16 where oneDNN has native half-precision matmul (AVX512-FP16 /
    AMX: ~2x faster than float32 here, similarity resolution ~5e-4 near 0.8) and
    float32 elsewhere, where half matmul on CPU is emulated and slow. bfloat16 is
    faster still but rounds similarities to ~4e-3, which creates argmax ties.
    """
    if name != "auto":
        try:
            return _DTYPES[name]
        except KeyError:
            raise ValueError(f"match dtype must be auto or one of {sorted(_DTYPES)}") from None
    try:
        fp16_ok = bool(torch.ops.mkldnn._is_mkldnn_fp16_supported())
    except (AttributeError, RuntimeError):
        fp16_ok = False
    return torch.float16 if fp16_ok else torch.float32


class MutualNNMatcher:
    """Mutual nearest neighbours with a cosine-similarity floor.

    Parameters
    ----------
    min_similarity
        Matches need s_ij > min_similarity.
    dtype
        "auto", "float32", "float16" or "bfloat16" (see :func:`resolve_match_dtype`).
    """

    def __init__(self, min_similarity: float = 0.82, dtype: str = "auto") -> None:
        self.min_similarity = float(min_similarity)
        self.dtype = resolve_match_dtype(dtype)

    @torch.inference_mode()
    def match_batch(
        self, query: torch.Tensor, candidates: torch.Tensor, counts: torch.Tensor
    ) -> list[PairMatches]:
        """Match (Nq, D) against (C, K, D) padded candidates with (C,) valid counts."""
        q = torch.as_tensor(query).to(self.dtype)
        m = torch.as_tensor(candidates).to(self.dtype)
        counts = torch.as_tensor(counts, dtype=torch.long)
        n_cand = m.shape[0]
        if n_cand == 0 or q.shape[0] == 0 or m.shape[1] == 0:
            return [_empty() for _ in range(n_cand)]
        sim = torch.matmul(q, m.transpose(1, 2))  # (C, Nq, K): the one batched product
        if self.min_similarity <= 0.0:
            # zero padding rows would otherwise win whenever all real scores are < 0
            pad = torch.arange(m.shape[1])[None, :] >= counts[:, None]
            sim.masked_fill_(pad[:, None, :], float("-inf"))
        best, j = sim.max(dim=2)  # (C, Nq)
        c_idx, i_idx = torch.nonzero(best > self.min_similarity, as_tuple=True)
        if c_idx.numel() == 0:
            return [_empty() for _ in range(n_cand)]
        j_idx = j[c_idx, i_idx]
        back = torch.matmul(m[c_idx, j_idx], q.T)  # (P, Nq): only the columns needed
        mutual = back.argmax(dim=1) == i_idx
        c_idx, i_idx, j_idx = c_idx[mutual], i_idx[mutual], j_idx[mutual]
        s = best[c_idx, i_idx].float()
        return _split(n_cand, c_idx, i_idx, j_idx, s)


def _empty() -> PairMatches:
    return PairMatches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))


def _split(
    n_cand: int, c_idx: torch.Tensor, i_idx: torch.Tensor, j_idx: torch.Tensor, s: torch.Tensor
) -> list[PairMatches]:
    # nonzero() returns candidates in ascending order, so each is one contiguous run
    c = c_idx.numpy()
    bounds = np.searchsorted(c, np.arange(n_cand + 1))
    i_np, j_np, s_np = i_idx.numpy(), j_idx.numpy(), s.numpy()
    return [
        PairMatches(i_np[a:b].copy(), j_np[a:b].copy(), s_np[a:b].copy())
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]


def match_pair(
    query: np.ndarray, other: np.ndarray, min_similarity: float = 0.82, dtype: str = "float32"
) -> PairMatches:
    """MNN between two descriptor sets (Nq, D) and (K, D), a convenience for tests/tools."""
    cand = torch.as_tensor(np.asarray(other, np.float32))[None]
    counts = torch.tensor([cand.shape[1]])
    q = torch.as_tensor(np.asarray(query, np.float32))
    return MutualNNMatcher(min_similarity, dtype).match_batch(q, cand, counts)[0]
