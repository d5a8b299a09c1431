"""FAISS traversal indexes: exact search, and the stated recall of the approximate kinds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.domain.retrieval.faiss_index import FaissTraversalIndex, build_index


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def clustered(rng: np.random.Generator, n: int, d: int = 128, modes: int = 2000) -> np.ndarray:
    """Unit vectors around ``modes`` centres: global descriptors of places cluster too."""
    centres = unit(rng.standard_normal((modes, d)))
    return unit(centres[rng.integers(0, modes, n)] + 0.1 * rng.standard_normal((n, d)))


def recall_at(approx: np.ndarray, exact: np.ndarray) -> float:
    """Fraction of the exact top-n that the approximate top-n also returns."""
    return float(
        np.mean([len(set(a) & set(e)) / len(e) for a, e in zip(approx, exact, strict=True)])
    )


def test_flat_is_exact(rng: np.random.Generator) -> None:
    x = unit(rng.standard_normal((500, 32)))
    q = unit(rng.standard_normal((20, 32)))
    scores, rows = build_index(x, "flat").search(q, 5)
    expected = np.argsort(-(q @ x.T), axis=1)[:, :5]
    np.testing.assert_array_equal(rows, expected)
    np.testing.assert_allclose(scores, np.take_along_axis(q @ x.T, expected, 1), atol=1e-5)


def test_missing_results_are_minus_one(rng: np.random.Generator) -> None:
    _, rows = build_index(unit(rng.standard_normal((2, 8))), "flat").search(
        unit(rng.standard_normal((1, 8))), 4
    )
    assert rows.tolist() == [[rows[0, 0], rows[0, 1], -1, -1]]


# Stated recall@3 against IndexFlatIP: 20,000 128-d unit vectors around 2,000 modes,
# 200 noisy queries, default parameters (IVF: nlist = 512, nprobe = 128; HNSW: M = 32,
# efSearch = 64). Measured with seed 0: IVF 0.930, HNSW 0.970 (IVF reaches 0.987 at
# nprobe = 256, HNSW 0.987 / 0.997 at efSearch = 128 / 256). Floors leave room for FAISS
# changes. These clusters of ten near-duplicates are harder than a map: on the paper
# crop's VLAD descriptors (6,300 images, 2,100 queries) both kinds return the exact
# top-3 at their defaults (recall 1.000; HNSW 0.996 at efSearch = 32).
STATED_RECALL = {"ivf": 0.90, "hnsw": 0.95}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_approximate_index_recall_against_flat(rng: np.random.Generator, kind: str) -> None:
    x = clustered(rng, 20_000)
    q = unit(x[rng.choice(len(x), 200, replace=False)] + 0.1 * rng.standard_normal((200, 128)))
    _, exact = build_index(x, "flat").search(q, 3)
    index = build_index(x, kind)
    assert index.kind == kind
    _, approx = index.search(q, 3)
    assert recall_at(approx, exact) >= STATED_RECALL[kind]


def test_ivf_with_too_few_vectors_falls_back_to_flat(rng: np.random.Generator) -> None:
    assert build_index(unit(rng.standard_normal((300, 16))), "ivf").kind == "flat"
    assert build_index(unit(rng.standard_normal((300, 16))), "auto").kind == "flat"


@pytest.mark.parametrize("kind", ["flat", "hnsw"])
def test_save_and_load_keep_kind_and_results(
    rng: np.random.Generator, tmp_path: Path, kind: str
) -> None:
    x = unit(rng.standard_normal((400, 16)))
    index = build_index(x, kind)
    index.save(tmp_path / "index.faiss")
    loaded = FaissTraversalIndex.load(tmp_path / "index.faiss")
    assert (loaded.kind, loaded.ntotal, loaded.dim) == (kind, 400, 16)
    q = unit(rng.standard_normal((5, 16)))
    np.testing.assert_array_equal(loaded.search(q, 3)[1], index.search(q, 3)[1])


def test_bad_inputs(rng: np.random.Generator, tmp_path: Path) -> None:
    index = build_index(unit(rng.standard_normal((10, 8))), "flat")
    with pytest.raises(ValueError, match="queries must be"):
        index.search(np.zeros((1, 9), np.float32), 1)
    with pytest.raises(ValueError, match="index kind"):
        build_index(np.zeros((10, 8), np.float32), "lsh")
    (tmp_path / "junk.faiss").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable FAISS index"):
        FaissTraversalIndex.load(tmp_path / "junk.faiss")
