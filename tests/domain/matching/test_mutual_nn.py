"""Mutual nearest neighbours: exact, symmetric, thresholded, and batched = per pair."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.domain.matching.mutual_nn import MutualNNMatcher, match_pair


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def brute_force_mnn(a: np.ndarray, b: np.ndarray, thr: float) -> set[tuple[int, int]]:
    s = a @ b.T
    fwd, bwd = s.argmax(1), s.argmax(0)
    return {(i, int(j)) for i, j in enumerate(fwd) if bwd[j] == i and s[i, j] > thr}


@pytest.fixture
def pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Query (300, 64) and a map image (400, 64) sharing 150 noisy keypoints."""
    shared = unit(rng.standard_normal((150, 64)))
    q = unit(np.concatenate([shared + 0.06 * rng.standard_normal((150, 64)),
                             rng.standard_normal((150, 64))]))  # fmt: skip
    m = unit(np.concatenate([shared + 0.06 * rng.standard_normal((150, 64)),
                             rng.standard_normal((250, 64))]))  # fmt: skip
    return q, m[rng.permutation(400)]


def _pairs(matches) -> set[tuple[int, int]]:
    return set(zip(matches.query_idx.tolist(), matches.map_idx.tolist(), strict=True))


def test_equals_brute_force(pair: tuple[np.ndarray, np.ndarray]) -> None:
    q, m = pair
    got = match_pair(q, m, 0.5)
    assert _pairs(got) == brute_force_mnn(q, m, 0.5)
    assert len(got) > 100


def test_is_mutual_symmetric(pair: tuple[np.ndarray, np.ndarray]) -> None:
    q, m = pair
    forward = _pairs(match_pair(q, m, 0.3))
    backward = {(i, j) for j, i in _pairs(match_pair(m, q, 0.3))}
    assert forward == backward


@pytest.mark.parametrize("thr", [0.2, 0.6, 0.9])
def test_respects_the_threshold(pair: tuple[np.ndarray, np.ndarray], thr: float) -> None:
    q, m = pair
    got = match_pair(q, m, thr)
    np.testing.assert_allclose(
        got.similarity, (q[got.query_idx] * m[got.map_idx]).sum(1), atol=1e-5
    )
    assert np.all(got.similarity > thr)
    assert _pairs(got) <= _pairs(match_pair(q, m, thr - 0.1))


def test_one_to_one(pair: tuple[np.ndarray, np.ndarray]) -> None:
    got = match_pair(*pair, 0.0)
    assert len(set(got.query_idx)) == len(got) == len(set(got.map_idx))


def test_batched_with_padding_equals_each_pair(rng: np.random.Generator) -> None:
    q = unit(rng.standard_normal((200, 64)))
    sizes = [300, 120, 0, 256]
    cands = [unit(np.concatenate([q[:60] + 0.2 * rng.standard_normal((60, 64)),
                                  rng.standard_normal((n - 60, 64))])) if n else
             np.zeros((0, 64), np.float32) for n in sizes]  # fmt: skip
    padded = np.zeros((len(sizes), max(sizes), 64), np.float32)
    for c, x in enumerate(cands):
        padded[c, : len(x)] = x
    for thr in (0.5, -1.0):  # a non-positive floor must still ignore the zero padding
        batch = MutualNNMatcher(thr).match_batch(
            torch.from_numpy(q), torch.from_numpy(padded), torch.tensor(sizes)
        )
        assert len(batch) == len(sizes)
        each = MutualNNMatcher(thr).match_each(
            torch.from_numpy(q), [torch.from_numpy(x.astype(np.float16)) for x in cands]
        )
        for c, x in enumerate(cands):
            expected = brute_force_mnn(q, x, thr) if len(x) else set()
            assert _pairs(batch[c]) == expected
            assert np.all(batch[c].map_idx < max(sizes[c], 1))
            # unpadded fp16 candidates, as the localizer reads them: the fp16 rows match alike
            half = MutualNNMatcher(thr).match_batch(
                torch.from_numpy(q), torch.from_numpy(padded.astype(np.float16)[c : c + 1]),
                torch.tensor([sizes[c]]),
            )[0]  # fmt: skip
            assert _pairs(each[c]) == _pairs(half)


def test_empty_inputs() -> None:
    m = MutualNNMatcher(0.8)
    out = m.match_batch(torch.zeros((0, 64)), torch.zeros((2, 10, 64)), torch.tensor([10, 10]))
    assert [len(x) for x in out] == [0, 0]
    assert m.match_batch(torch.zeros((5, 64)), torch.zeros((0, 10, 64)), torch.tensor([])) == []


def test_exact_ties_keep_one_to_one() -> None:
    # two identical query descriptors tie for every map keypoint: like argmax, only
    # the first of them may be matched, and each map keypoint at most once
    q = unit(np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    m = unit(np.array([[1.0, 0.05, 0.0], [0.0, 1.0, 0.05]]))
    got = match_pair(q, m, 0.5)
    assert _pairs(got) == brute_force_mnn(q, m, 0.5) == {(0, 0), (2, 1)}
