from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.contours import (
    conformal_log_thresholds,
    hdr_areas,
    hdr_level_of,
    hdr_log_thresholds,
    in_hdr,
    mixture_logpdf,
    sample_log_density,
    sample_with_log_density,
)
from app.domain.types import Gaussian, GaussianMixture

COV = np.array([[4.0, 1.2], [1.2, 1.0]])
SINGLE = GaussianMixture.single(Gaussian(np.array([1.0, -2.0]), COV))


def _chi2_2(c: float) -> float:
    return -2.0 * np.log1p(-c)


@pytest.mark.parametrize("level", [0.05, 0.5, 0.68, 0.95, 0.997], ids=lambda c: f"c{c}")
def test_hdr_of_a_gaussian_is_its_chi_square_ellipse(level: float) -> None:
    # log N at Mahalanobis^2 = chi2_2(c): the ellipse's contour
    log_det = np.log(np.linalg.det(COV))
    analytic = -0.5 * _chi2_2(level) - np.log(2 * np.pi) - 0.5 * log_det
    t = hdr_log_thresholds(SINGLE, [level])[0]
    # Monte Carlo error of the (1 - c) quantile of log p with n = 20 000 draws: log p is
    # a constant minus an Exp(1) variable, whose c-quantile has the standard error
    # sqrt(c / ((1 - c) n)) (0.03 at c = 0.95, 0.13 at 0.997); 4 of them, plus round-off
    # (the former 0.03 + 0.02 chi2 was 2.9 and 2.0 standard errors at 0.95 and 0.997)
    se = np.sqrt(level / ((1.0 - level) * 20_000))
    assert t == pytest.approx(analytic, abs=4.0 * se + 0.01)

    rng = np.random.default_rng(1)
    pts = SINGLE.means[0] + rng.uniform(-8, 8, (4000, 2))
    d = pts - SINGLE.means[0]
    maha = np.einsum("ij,jk,ik->i", d, np.linalg.inv(COV), d)
    inside = in_hdr(SINGLE, pts, t)
    far_from_edge = np.abs(maha - _chi2_2(level)) > 0.1 * (1 + _chi2_2(level))
    np.testing.assert_array_equal(inside[far_from_edge], (maha <= _chi2_2(level))[far_from_edge])


def test_hdr_level_of_a_gaussian_point() -> None:
    pts = np.array([[1.0, -2.0], [3.0, -2.0], [1.0, 0.5]])
    d = pts - SINGLE.means[0]
    maha = np.einsum("ij,jk,ik->i", d, np.linalg.inv(COV), d)
    np.testing.assert_allclose(hdr_level_of(SINGLE, pts), 1 - np.exp(-maha / 2), atol=0.01)


def test_hdr_area_of_a_gaussian_is_the_ellipse_area() -> None:
    _, lp = sample_with_log_density(SINGLE, 20_000, 0)
    levels = np.array([0.5, 0.9])
    areas = hdr_areas(lp, hdr_log_thresholds(SINGLE, levels))
    expected = np.pi * np.array([_chi2_2(c) for c in levels]) * np.sqrt(np.linalg.det(COV))
    np.testing.assert_allclose(areas, expected, rtol=0.04)
    assert np.isinf(hdr_areas(lp, np.array([-np.inf]))[0])


def test_sample_with_log_density_reuses_the_same_draws() -> None:
    mix = GaussianMixture(
        np.array([0.7, 0.3]), np.array([[0.0, 0.0], [5.0, 1.0]]), np.stack([COV, np.eye(2)])
    )
    _, lp = sample_with_log_density(mix, 5000, 3)
    np.testing.assert_array_equal(np.sort(lp), sample_log_density(mix, 5000, 3))


def test_conformal_thresholds_cover_the_data(rng: np.random.Generator) -> None:
    mix = GaussianMixture(
        np.array([0.7, 0.3]), np.array([[0.0, 0.0], [5.0, 1.0]]), np.stack([COV, np.eye(2)])
    )
    pts = rng.normal(size=(300, 2)) * 3.0  # not from the mixture: recalibration fixes that
    lp = mixture_logpdf(mix, pts)
    levels = np.array([0.5, 0.9, 0.997])
    t, ok, above, at = conformal_log_thresholds(lp, np.ones(300), levels)
    assert ok.tolist() == [True, True, False]
    assert np.isneginf(t[2])
    for c, tc in zip(levels[:2], t[:2], strict=True):
        assert np.mean(lp >= tc) >= c
    np.testing.assert_allclose(above[:2] + at[:2], [np.mean(lp >= tc) for tc in t[:2]])
