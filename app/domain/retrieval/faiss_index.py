"""FAISS indexes over one traversal's global descriptors (inner product on unit vectors).

Kinds:

``flat``
    ``IndexFlatIP``: exact search, the default. Cost is linear in the traversal
    size: ~3 ms per 14k images of 512-d on 2 cores.
``ivf``
    ``IndexIVFFlat`` with ``nlist ~ 4 sqrt(N)`` k-means cells, ``nprobe = max(16, nlist / 4)``
    of them scanned per query. Approximate: recall against ``flat`` is measured in
    tests/domain/retrieval/test_faiss_index.py.
``hnsw``
    ``IndexHNSWFlat`` graph (M = 32, efSearch = 64). Approximate, slower to build.
``auto``
    ``flat`` up to ``AUTO_FLAT_MAX`` images, ``hnsw`` above (better recall per
    microsecond than IVF on our descriptors).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import faiss
import numpy as np

from app.domain.retrieval.base import F32, I64

INDEX_KINDS = ("flat", "ivf", "hnsw", "auto")
AUTO_FLAT_MAX = 4096
_MIN_POINTS_PER_CELL = 39  # faiss's own floor for k-means training
_MIN_IVF_CELLS = 8


class FaissTraversalIndex:
    """A :class:`~app.domain.retrieval.base.TraversalIndex` backed by a FAISS index."""

    def __init__(self, index: faiss.Index, kind: str) -> None:
        if index.metric_type != faiss.METRIC_INNER_PRODUCT:
            raise ValueError("traversal indexes must use the inner-product metric")
        self.index = index
        self.kind = kind

    @property
    def ntotal(self) -> int:
        return int(self.index.ntotal)

    @property
    def dim(self) -> int:
        return int(self.index.d)

    def search(self, queries: F32, n: int) -> tuple[F32, I64]:
        """Top-``n`` rows for each query (m, dim); rows -1 where fewer exist."""
        q = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        if q.shape[1] != self.dim:
            raise ValueError(f"queries must be (m, {self.dim}), got {q.shape}")
        if n <= 0 or self.ntotal == 0:
            return np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64)
        scores, rows = self.index.search(q, int(n))
        return scores, rows.astype(np.int64)

    def set_search_params(self, nprobe: int | None = None, ef_search: int | None = None) -> None:
        """Trade speed for recall on approximate kinds (ignored by ``flat``)."""
        ivf = faiss.try_extract_index_ivf(self.index)
        if ivf is not None and nprobe is not None:
            ivf.nprobe = int(min(nprobe, ivf.nlist))
        if self.kind == "hnsw" and ef_search is not None:
            faiss.downcast_index(self.index).hnsw.efSearch = int(ef_search)  # type: ignore[attr-defined]  # IndexHNSW* has .hnsw; stubs say Index

    def save(self, path: str | Path) -> None:
        """Write atomically (temporary file + rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            faiss.write_index(self.index, tmp)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> FaissTraversalIndex:
        try:
            index = faiss.read_index(str(path))
        except RuntimeError as exc:
            raise ValueError(f"{path}: not a readable FAISS index ({exc})") from exc
        return cls(index, _kind_of(index))


def _kind_of(index: faiss.Index) -> str:
    if faiss.try_extract_index_ivf(index) is not None:
        return "ivf"
    if isinstance(faiss.downcast_index(index), faiss.IndexHNSW):
        return "hnsw"
    return "flat"


def build_index(
    vectors: F32,
    kind: str = "flat",
    *,
    nlist: int | None = None,
    nprobe: int | None = None,
    hnsw_m: int = 32,
    ef_search: int = 64,
    seed: int = 0,
) -> FaissTraversalIndex:
    """Index unit vectors (N, dim) for inner-product search.

    Parameters
    ----------
    kind
        One of :data:`INDEX_KINDS`.
    nlist, nprobe
        IVF cells and cells scanned per query; defaults round(4 sqrt(N)) (at most
        N / 39, the k-means training floor; under 8 cells ``ivf`` falls back to
        ``flat``) and max(16, nlist / 4).
    hnsw_m, ef_search
        HNSW graph degree and search breadth.
    """
    x = np.ascontiguousarray(vectors, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"vectors must be (N, dim), got {x.shape}")
    if kind not in INDEX_KINDS:
        raise ValueError(f"index kind must be one of {INDEX_KINDS}, got {kind!r}")
    n, d = x.shape
    if kind == "auto":
        kind = "flat" if n <= AUTO_FLAT_MAX else "hnsw"
    # k-means needs ~39 points per cell; too few cells make IVF pointless
    nlist = min(nlist or round(4 * np.sqrt(max(n, 1))), n // _MIN_POINTS_PER_CELL)
    if kind == "ivf" and nlist < _MIN_IVF_CELLS:
        kind = "flat"
    if kind == "flat":
        index: faiss.Index = faiss.IndexFlatIP(d)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efSearch = ef_search
    else:
        index = faiss.IndexIVFFlat(faiss.IndexFlatIP(d), d, nlist, faiss.METRIC_INNER_PRODUCT)
        index.cp.seed = seed
        index.train(x)
        index.nprobe = int(min(nlist, nprobe or max(16, nlist // 4)))
    index.add(x)
    return FaissTraversalIndex(index, kind)
