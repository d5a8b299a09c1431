from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.base import ErrorModelFormatError
from app.domain.error_model.binning import (
    BinningConfig,
    NkpmBinning,
    adaptive_binning,
    fixed_width_binning,
    make_binning,
    merge_sparse_bins,
)


def test_fixed_width_bins_are_the_papers() -> None:
    n_kpm = np.arange(0, 1001)
    b = fixed_width_binning(n_kpm, width=200)
    assert b.lower == (0.0, 200.0, 400.0, 600.0, 800.0, 1000.0)
    assert b.edges(0) == (0.0, 200.0)
    assert b.edges(b.n_bins - 1) == (1000.0, float("inf"))


@pytest.mark.parametrize(
    ("n_kpm", "expected"),
    [(-5, 0), (0, 0), (199, 0), (200, 1), (399.5, 1), (400, 2), (10_000, 2)],
    ids=["below-first", "zero", "inside", "edge-goes-up", "fractional", "last-edge", "beyond-last"],
)
def test_lookup_covers_every_n_kpm(n_kpm: float, expected: int) -> None:
    b = NkpmBinning((0.0, 200.0, 400.0))
    assert b.index(n_kpm) == expected
    assert b.indices(np.array([n_kpm]))[0] == expected


def test_fixed_width_caps_bins_and_merges_empty_ones() -> None:
    n_kpm = np.array([10, 20, 250, 260, 900, 2500])  # nothing in 400-800, 1000-2400
    assert fixed_width_binning(n_kpm, 200, max_bins=4).lower == (0.0, 200.0, 600.0)
    b = fixed_width_binning(n_kpm, 200)
    assert np.all(b.counts(n_kpm) >= 1)
    assert b.index(2500) == b.n_bins - 1


@pytest.mark.parametrize(
    ("n_bins", "min_count"),
    [(8, 50), (20, 30), (4, 200)],
    ids=["default", "many-small", "few-large"],
)
def test_adaptive_bins_respect_the_minimum_count(
    rng: np.random.Generator, n_bins: int, min_count: int
) -> None:
    # a third of the records at n_kpm = 0 (failed verification) and a long tail
    n_kpm = np.concatenate([np.zeros(300), np.floor(rng.lognormal(5, 1, 600))])
    b = adaptive_binning(n_kpm, n_bins, min_count)
    counts = b.counts(n_kpm)
    assert counts.sum() == n_kpm.size
    assert np.all(counts >= min_count)
    assert b.n_bins <= n_bins


def test_sparse_bins_merge_into_their_smaller_neighbour() -> None:
    n_kpm = np.array([5] * 100 + [150] * 3 + [250] * 60 + [450] * 2)
    lower = merge_sparse_bins((0, 100, 200, 400), n_kpm, min_count=10)
    # the 2-record top bin has one neighbour (-> 62); the 3-record bin then joins its
    # smaller neighbour, the 62 rather than the 100
    assert lower == (0, 100)
    counts = NkpmBinning(tuple(float(v) for v in lower)).counts(n_kpm)
    assert counts.tolist() == [100, 65]


def test_make_binning_follows_the_config(rng: np.random.Generator) -> None:
    n_kpm = rng.integers(0, 1200, 2000)
    assert make_binning(n_kpm, BinningConfig(kind="fixed", width=300)).lower[:3] == (
        0.0,
        300.0,
        600.0,
    )
    adaptive = make_binning(n_kpm, BinningConfig(kind="adaptive", n_bins=5, min_count=100))
    assert adaptive.kind == "adaptive" and adaptive.n_bins == 5


def test_binning_round_trip_and_refusals() -> None:
    b = NkpmBinning((0.0, 37.0, 120.0), "adaptive")
    assert NkpmBinning.from_dict(b.to_dict()) == b
    d = b.to_dict() | {"format_version": 99}
    with pytest.raises(ErrorModelFormatError, match="newer"):
        NkpmBinning.from_dict(d)
    with pytest.raises(ErrorModelFormatError, match="strictly increasing"):
        NkpmBinning.from_dict(b.to_dict() | {"lower_edges": [0, 50, 20]})
