"""The retrieval contract: global descriptors in, ranked map rows out.

A :class:`TraversalIndex` searches one traversal's global descriptors (unit vectors,
inner product = cosine). A :class:`CandidateRetriever` turns a query descriptor into
:class:`~app.domain.types.RetrievalHit` candidates across traversals — top-n of
*each* traversal (the paper's method) or top n*L of all pooled (the naive baseline).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import numpy.typing as npt

from app.domain.types import RetrievalHit

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


class TraversalIndex(Protocol):
    """Nearest-neighbour search over one traversal's descriptors (ntotal, dim).

    ``search`` takes queries (m, dim) float32 and returns scores (m, n) float32 and
    rows (m, n) int64, best first; missing results (n > ntotal) are row -1.
    """

    kind: str

    @property
    def ntotal(self) -> int: ...

    @property
    def dim(self) -> int: ...

    def search(self, queries: F32, n: int) -> tuple[F32, I64]: ...


class CandidateRetriever(Protocol):
    """Candidates for one query descriptor (dim,) among ``traversals`` (None: all)."""

    def retrieve(
        self, descriptor: F32, n: int, traversals: Sequence[str] | None = None
    ) -> list[RetrievalHit]: ...
