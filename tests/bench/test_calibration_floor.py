"""bench/calibration_floor.py: the oracle ECE is small without per-pair offsets and
large when one offset per traversal dominates its scatter."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

PATH = Path(__file__).resolve().parents[2] / "bench" / "calibration_floor.py"


@pytest.fixture(scope="module")
def floor():
    spec = importlib.util.spec_from_file_location("calibration_floor", PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pairs(rng, offset_sd, scatter_sd, n_pairs=8, n=700):
    return [rng.normal(0, offset_sd, 2) + rng.normal(0, scatter_sd, (n, 2)) for _ in range(n_pairs)]


def test_no_offsets_oracle_is_calibrated(floor):
    rng = np.random.default_rng(1)
    pairs = _pairs(rng, 0.0, 0.5)
    values = [floor.ece(p, floor.oracle_bounds(pairs[:i] + pairs[i + 1:], pairs[:i] + pairs[i + 1:],
                                               rng, 50_000)) for i, p in enumerate(pairs)]  # fmt: skip
    assert max(values) < 0.05
    _, _, q = floor.gaussian_expectation(pairs, rng, 50_000, worlds=50)
    assert q[1] < 0.04


def test_dominant_offsets_put_a_floor_under_the_ece(floor):
    rng = np.random.default_rng(2)
    pairs = _pairs(rng, 1.0, 0.2)
    values = [floor.ece(p, floor.oracle_bounds(pairs[:i] + pairs[i + 1:], [p], rng, 50_000))
              for i, p in enumerate(pairs)]  # fmt: skip
    assert np.mean(values) > 0.15
    S, W, q = floor.gaussian_expectation(pairs, rng, 50_000, worlds=50)
    assert np.trace(S) > 5 * np.trace(W)
    assert q[1] > 0.15


def test_pair_errors_groups_by_query_and_match(floor):
    from app.domain.error_model.records import ErrorRecords

    n = 60
    rec = ErrorRecords(
        n_kpm=np.full(2 * n, 100), err_ego=np.zeros((2 * n, 2)),
        db_traversal=np.array(["a"] * n + ["b"] * n), query_traversal=np.array(["b"] * n + ["a"] * n),
        db_condition=np.full(2 * n, "day"), query_condition=np.full(2 * n, "day"),
        status=np.full(2 * n, "ok"),
    )  # fmt: skip
    assert sorted(floor.pair_errors(rec, 50)) == [("a", "b"), ("b", "a")]
    assert floor.pair_errors(rec, 61) == {}
