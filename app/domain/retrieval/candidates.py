"""Candidate retrieval across traversals: per-traversal top-n, or the pooled baseline.

The paper (§ Location Prediction from Image Retrieval) retrieves the top-n images of
*each* of the L traversals because one pooled database is biased toward the
traversal whose colour and lighting look most like the query. :class:`PooledRetriever`
is that naive baseline — one index over all traversals, top n*L overall — kept for
comparison (``evaluate_retrieval(mode="pooled")``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from app.domain.retrieval.base import F32, TraversalIndex
from app.domain.retrieval.faiss_index import build_index
from app.domain.types import RetrievalHit

RETRIEVAL_MODES = ("per-traversal", "pooled")


def _check_names(known: Sequence[str], wanted: Sequence[str] | None) -> list[str]:
    names = list(known) if wanted is None else list(wanted)
    unknown = [t for t in names if t not in known]
    if unknown:
        raise KeyError(f"unknown traversal(s) {unknown}; the map has {list(known)}")
    return names


class PerTraversalRetriever:
    """Top-``n`` of every traversal: n*L hits, grouped by traversal, best first in each.

    Parameters
    ----------
    indexes
        One index per traversal name.
    image_ids
        Image ids per traversal, row-aligned with its index.
    """

    def __init__(
        self, indexes: Mapping[str, TraversalIndex], image_ids: Mapping[str, Sequence[str]]
    ) -> None:
        for name, index in indexes.items():
            if index.ntotal != len(image_ids[name]):
                raise ValueError(
                    f"traversal {name!r}: index has {index.ntotal} rows "
                    f"but the table has {len(image_ids[name])} images"
                )
        self.indexes = dict(indexes)
        self.image_ids = {k: list(v) for k, v in image_ids.items()}

    @property
    def traversals(self) -> list[str]:
        return list(self.indexes)

    def retrieve(
        self, descriptor: F32, n: int, traversals: Sequence[str] | None = None
    ) -> list[RetrievalHit]:
        q = np.asarray(descriptor, np.float32).reshape(1, -1)
        hits: list[RetrievalHit] = []
        for name in _check_names(self.traversals, traversals):
            scores, rows = self.indexes[name].search(q, n)
            ids = self.image_ids[name]
            hits += [
                RetrievalHit(name, int(r), ids[r], float(s))
                for s, r in zip(scores[0], rows[0], strict=True)
                if r >= 0
            ]
        return hits


class PooledRetriever:
    """Top ``n * L`` over all L searched traversals pooled into one exact index.

    The pooled index for a traversal subset is built on first use and cached (an
    ``IndexFlatIP`` over the concatenated descriptors: building is a copy).
    """

    def __init__(self, vectors: Mapping[str, F32], image_ids: Mapping[str, Sequence[str]]) -> None:
        self.vectors = {k: np.ascontiguousarray(v, np.float32) for k, v in vectors.items()}
        self.image_ids = {k: list(v) for k, v in image_ids.items()}
        self._pools: dict[tuple[str, ...], tuple[TraversalIndex, list[tuple[str, int]]]] = {}

    @property
    def traversals(self) -> list[str]:
        return list(self.vectors)

    def _pool(self, names: tuple[str, ...]) -> tuple[TraversalIndex, list[tuple[str, int]]]:
        if names not in self._pools:
            index = build_index(np.concatenate([self.vectors[t] for t in names]), "flat")
            rows = [(t, r) for t in names for r in range(len(self.vectors[t]))]
            self._pools[names] = (index, rows)
        return self._pools[names]

    def retrieve(
        self, descriptor: F32, n: int, traversals: Sequence[str] | None = None
    ) -> list[RetrievalHit]:
        names = tuple(_check_names(self.traversals, traversals))
        index, rows = self._pool(names)
        scores, found = index.search(np.asarray(descriptor, np.float32).reshape(1, -1),
                                     n * len(names))  # fmt: skip
        hits = []
        for s, r in zip(scores[0], found[0], strict=True):
            if r >= 0:
                t, row = rows[r]
                hits.append(RetrievalHit(t, row, self.image_ids[t][row], float(s)))
        return hits
