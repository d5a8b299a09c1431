"""VLAD invariants, PCA whitening, and the vocabulary's versioned format."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.features.vlad import (
    VOCABULARY_FORMAT_VERSION,
    VladVocabulary,
    VocabularyError,
    fit_vocabulary,
    intra_normalize,
    learn_centroids,
    learn_pca,
    signed_sqrt,
    vlad,
    vlad_residuals,
)


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture
def images(rng: np.random.Generator) -> list[np.ndarray]:
    """30 'images' of 200 unit 16-d descriptors drawn around 8 shared modes."""
    modes = unit(rng.standard_normal((8, 16)))
    return [
        unit(modes[rng.integers(0, 8, 200)] + 0.3 * rng.standard_normal((200, 16)))
        for _ in range(30)
    ]


def test_residuals_match_the_definition(rng: np.random.Generator) -> None:
    x = unit(rng.standard_normal((50, 8)))
    c = unit(rng.standard_normal((4, 8)))
    expected = np.zeros((4, 8))
    for xi in x:
        i = np.argmin(((xi - c) ** 2).sum(1))
        expected[i] += xi - c[i]
    np.testing.assert_allclose(vlad_residuals(x, c), expected, atol=1e-5)


def test_vlad_is_unit_norm_and_intra_normalised(images: list[np.ndarray]) -> None:
    c = learn_centroids(np.concatenate(images), k=8, seed=0)
    for x in images[:5]:
        v = vlad(x, c)
        assert v.shape == (8 * 16,)
        assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
        blocks = intra_normalize(vlad_residuals(x, c))
        norms = np.linalg.norm(blocks, axis=1)
        assert np.all(np.isclose(norms, 1.0, atol=1e-5) | (norms == 0.0))
        # the final vector is the signed sqrt of those unit blocks, globally rescaled
        expected = signed_sqrt(blocks).reshape(-1)
        np.testing.assert_allclose(v, expected / np.linalg.norm(expected), atol=1e-5)


def test_intra_normalisation_stops_a_bursty_cluster_dominating(rng: np.random.Generator) -> None:
    c = unit(np.eye(4, dtype=np.float32) + 0.01)
    burst = unit(np.tile(c[0], (500, 1)) + 0.05 * rng.standard_normal((500, 4)))
    rare = unit(np.tile(c[1], (5, 1)) + 0.05 * rng.standard_normal((5, 4)))
    v = vlad(np.concatenate([burst, rare]), c).reshape(4, 4)
    assert np.linalg.norm(v[1]) == pytest.approx(np.linalg.norm(v[0]), rel=0.5)


def test_signed_sqrt_keeps_sign() -> None:
    np.testing.assert_allclose(signed_sqrt(np.array([-4.0, 0.0, 9.0])), [-2.0, 0.0, 3.0])


def test_kmeans_is_deterministic_given_the_seed(images: list[np.ndarray]) -> None:
    x = np.concatenate(images)
    np.testing.assert_array_equal(learn_centroids(x, 8, seed=3), learn_centroids(x, 8, seed=3))


def test_pca_whitening_decorrelates_training_vlads(rng: np.random.Generator) -> None:
    x = rng.standard_normal((400, 20)) @ rng.standard_normal((20, 20))
    mean, proj = learn_pca(x.astype(np.float32), dim=10, whiten=True, eig_floor=0.0)
    y = (x - mean) @ proj.T
    np.testing.assert_allclose(np.cov(y.T), np.eye(10), atol=0.05)


def test_pca_dim_is_capped_by_the_training_set(rng: np.random.Generator) -> None:
    _, proj = learn_pca(rng.standard_normal((12, 50)).astype(np.float32), dim=512)
    assert proj.shape == (11, 50)


def test_vocabulary_encodes_unit_vectors_and_round_trips(images: list[np.ndarray]) -> None:
    vocab = fit_vocabulary(images, k=8, pca_dim=16, seed=0, meta={"preset": "test"})
    g = vocab.encode(images[0])
    assert g.shape == (16,) and np.linalg.norm(g) == pytest.approx(1.0, abs=1e-5)
    meta, arrays = vocab.to_dict()
    assert meta["format_version"] == VOCABULARY_FORMAT_VERSION and meta["preset"] == "test"
    again = VladVocabulary.from_dict(meta, arrays)
    np.testing.assert_array_equal(again.encode(images[1]), vocab.encode(images[1]))
    assert fit_vocabulary(images, k=8, pca_dim=None).dim == 8 * 16


def test_vocabulary_without_keypoints_still_encodes(images: list[np.ndarray]) -> None:
    vocab = fit_vocabulary(images, k=8, pca_dim=None)
    assert np.all(vocab.encode(np.zeros((0, 16), np.float32)) == 0.0)


def test_vocabulary_errors_are_clear(images: list[np.ndarray]) -> None:
    meta, arrays = fit_vocabulary(images, k=8, pca_dim=8).to_dict()
    with pytest.raises(VocabularyError, match="not supported"):
        VladVocabulary.from_dict({**meta, "format_version": 99}, arrays, where="v.json")
    with pytest.raises(VocabularyError, match="not a credloc"):
        VladVocabulary.from_dict({**meta, "format": "other"}, arrays)
    with pytest.raises(VocabularyError, match="PCA array"):
        VladVocabulary.from_dict(meta, {"centroids": arrays["centroids"]})
    with pytest.raises(VocabularyError, match="descriptors must be"):
        VladVocabulary.from_dict(meta, arrays).encode(np.zeros((5, 3), np.float32))
    with pytest.raises(VocabularyError, match="at least k"):
        learn_centroids(np.zeros((3, 16), np.float32), k=8)
