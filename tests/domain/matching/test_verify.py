"""MAGSAC++ verification: true two-view geometry verifies, degenerate input gives 0."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.matching.verify import MagsacVerifier


def two_views(
    rng: np.random.Generator, n: int, outliers: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Project n random 3-D points into two cameras 1 m apart; corrupt a fraction."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(6, 20, n)]
    a = np.deg2rad(8)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([1.0, 0.0, 0.2])

    def project(P: np.ndarray) -> np.ndarray:
        p = (K @ P.T).T
        return (p[:, :2] / p[:, 2:]).astype(np.float32)

    p1, p2 = project(X), project(X @ R.T + t)
    p1 += rng.normal(0, 0.3, p1.shape).astype(np.float32)
    bad = rng.random(n) < outliers
    p2[bad] = rng.uniform(0, 640, (bad.sum(), 2)).astype(np.float32)
    return p1, p2


def test_true_geometry_verifies(rng: np.random.Generator) -> None:
    p1, p2 = two_views(rng, 300, outliers=0.4)
    res = MagsacVerifier(2.0).verify(p1, p2)
    assert res.reason is None
    assert 150 <= res.n_inliers <= 200  # ~180 true correspondences
    assert res.inlier_mask.shape == (300,) and res.inlier_mask.sum() == res.n_inliers


@pytest.mark.parametrize("n", [0, 1, 5, 7])
def test_too_few_points_give_zero(rng: np.random.Generator, n: int) -> None:
    p1, p2 = two_views(rng, max(n, 1))
    res = MagsacVerifier().verify(p1[:n], p2[:n])
    assert (res.n_inliers, res.reason) == (0, "too_few_points")
    assert res.inlier_mask.shape == (n,)


@pytest.mark.parametrize(
    "kind", ["same-point", "collinear", "nan"], ids=["same-point", "collinear", "nan"]
)
def test_degenerate_points_give_zero_without_raising(kind: str) -> None:
    n = 30
    if kind == "same-point":
        p1 = np.full((n, 2), 100.0, np.float32)
    elif kind == "collinear":
        p1 = np.stack([np.linspace(0, 600, n), np.linspace(0, 400, n)], 1).astype(np.float32)
    else:
        p1 = np.full((n, 2), np.nan, np.float32)
    res = MagsacVerifier().verify(p1, p1 + 3.0)
    assert res.n_inliers == 0 and res.reason is not None


def test_random_correspondences_give_few_inliers(rng: np.random.Generator) -> None:
    p1 = rng.uniform(0, 640, (200, 2)).astype(np.float32)
    p2 = rng.uniform(0, 640, (200, 2)).astype(np.float32)
    assert MagsacVerifier(2.0).verify(p1, p2).n_inliers < 40


def test_shape_mismatch_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="differ"):
        MagsacVerifier().verify(np.zeros((10, 2)), np.zeros((9, 2)))
