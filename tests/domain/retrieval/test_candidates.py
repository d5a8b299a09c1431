"""Per-traversal top-n (the paper's method) versus the pooled top n*L baseline."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.retrieval.candidates import PerTraversalRetriever, PooledRetriever
from app.domain.retrieval.faiss_index import build_index


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture
def map_vectors(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Three traversals of 50 places; 'sunny' looks most like the query's condition."""
    places = unit(rng.standard_normal((50, 32)))
    bias = unit(rng.standard_normal(32))
    return {
        "sunny": unit(places + 0.3 * bias + 0.05 * rng.standard_normal((50, 32))),
        "night": unit(places - 0.3 * bias + 0.05 * rng.standard_normal((50, 32))),
        "rain": unit(places + 0.05 * rng.standard_normal((50, 32))),
    } | {"_query": unit(places + 0.6 * bias)}


def _retrievers(v: dict[str, np.ndarray]) -> tuple[PerTraversalRetriever, PooledRetriever]:
    names = [t for t in v if not t.startswith("_")]
    ids = {t: [f"{t}-{i}" for i in range(len(v[t]))] for t in names}
    per = PerTraversalRetriever({t: build_index(v[t], "flat") for t in names}, ids)
    return per, PooledRetriever({t: v[t] for t in names}, ids)


def test_per_traversal_gives_top_n_of_each(map_vectors: dict[str, np.ndarray]) -> None:
    per, _ = _retrievers(map_vectors)
    hits = per.retrieve(map_vectors["_query"][7], 3)
    assert [h.traversal for h in hits] == ["sunny"] * 3 + ["night"] * 3 + ["rain"] * 3
    for t in ("sunny", "night", "rain"):
        scores = [h.score for h in hits if h.traversal == t]
        assert scores == sorted(scores, reverse=True)
    assert {h.index for h in hits if h.index == 7} == {7}
    assert hits[0].image_id == f"sunny-{hits[0].index}"


def test_pooled_is_biased_to_the_most_similar_traversal(map_vectors: dict[str, np.ndarray]) -> None:
    """The paper's motivation: pooled candidates crowd into one traversal."""
    per, pooled = _retrievers(map_vectors)
    q = map_vectors["_query"][7]
    pooled_hits = pooled.retrieve(q, 3)
    assert len(pooled_hits) == 9
    assert sum(h.traversal == "sunny" for h in pooled_hits) > 3
    assert {h.traversal for h in per.retrieve(q, 3)} == {"sunny", "night", "rain"}
    scores = [h.score for h in pooled_hits]
    assert scores == sorted(scores, reverse=True)


def test_traversal_subsets(map_vectors: dict[str, np.ndarray]) -> None:
    per, pooled = _retrievers(map_vectors)
    q = map_vectors["_query"][3]
    assert {h.traversal for h in per.retrieve(q, 2, ["night"])} == {"night"}
    sub = pooled.retrieve(q, 2, ["night", "rain"])
    assert len(sub) == 4 and {h.traversal for h in sub} <= {"night", "rain"}
    with pytest.raises(KeyError, match="unknown traversal"):
        per.retrieve(q, 2, ["snow"])


def test_index_and_table_must_agree(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="rows"):
        PerTraversalRetriever({"a": build_index(unit(rng.standard_normal((5, 4))))}, {"a": ["x"]})
