"""Global-descriptor retrieval: one FAISS index per traversal, per-traversal or pooled."""

from app.domain.retrieval.base import CandidateRetriever, TraversalIndex
from app.domain.retrieval.candidates import (
    RETRIEVAL_MODES,
    PerTraversalRetriever,
    PooledRetriever,
)
from app.domain.retrieval.faiss_index import INDEX_KINDS, FaissTraversalIndex, build_index

__all__ = [
    "INDEX_KINDS",
    "RETRIEVAL_MODES",
    "CandidateRetriever",
    "FaissTraversalIndex",
    "PerTraversalRetriever",
    "PooledRetriever",
    "TraversalIndex",
    "build_index",
]
