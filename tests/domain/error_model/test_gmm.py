from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.error_model.base import DEFAULT_LEVELS, POOLED, CellSample
from app.domain.error_model.binning import NkpmBinning
from app.domain.error_model.contours import hdr_log_thresholds, sample_mixture
from app.domain.error_model.frames import ego_to_map
from app.domain.error_model.gmm import GmmConfig, GmmErrorModel, fit_gmm_cell
from app.domain.error_model.mixture_fit import fit_mixture, fit_points
from app.domain.error_model.synthetic import step_errors
from app.domain.types import FloatArray, GaussianMixture

LEVELS = np.asarray(DEFAULT_LEVELS)
TRUE = GaussianMixture(
    np.array([0.6, 0.3, 0.1]),
    np.array([[0.0, 0.0], [2.5, 0.5], [-4.0, 0.0]]),
    np.array([[[2.0, 0.3], [0.3, 0.4]], [[1.0, 0.0], [0.0, 0.6]], [[3.0, 0.0], [0.0, 1.0]]]),
)


def model_of(
    delta: FloatArray, config: GmmConfig | None = None, mode: str = "conformal"
) -> GmmErrorModel:
    cell = fit_gmm_cell(CellSample.unweighted(delta), LEVELS, config or GmmConfig())
    return GmmErrorModel("t", NkpmBinning((0.0,)), LEVELS, {POOLED: (cell,)}, mode)


def observed(model: GmmErrorModel, fresh: FloatArray, heading: float = 0.0) -> FloatArray:
    u = model.predict(10, heading)
    pts = ego_to_map(fresh, heading)
    return np.array([np.mean(u.contains(pts, c)) for c in LEVELS])


@pytest.mark.parametrize("mode", ["raw", "conformal"], ids=["raw-hdr", "conformal-hdr"])
def test_coverage_on_fresh_mixture_samples_matches_every_level(
    rng: np.random.Generator, mode: str
) -> None:
    n_fit, n_test = 3000, 6000
    fit = sample_mixture(TRUE, n_fit, rng)
    fresh = sample_mixture(TRUE, n_test, rng)
    model = model_of(fit, GmmConfig(n_components=3, tail_component=False, reg_covar=1e-3))
    model = model.with_hdr_mode(mode)
    assert model.hdr_mode == mode
    p = observed(model, fresh, heading=0.7)
    # sampling error of fit and test, plus the Monte Carlo error of the raw thresholds
    tol = 4 * np.sqrt(LEVELS * (1 - LEVELS) * (1 / n_fit + 1 / n_test)) + 0.005
    assert np.all(np.abs(p - LEVELS) <= tol), np.round(p - LEVELS, 4)


def test_stored_raw_thresholds_are_the_contours_ones(rng: np.random.Generator) -> None:
    config = GmmConfig(hdr_samples=5000, hdr_seed=7)
    model = model_of(sample_mixture(TRUE, 500, rng), config)
    cell = model.cells[POOLED][0]
    expected = hdr_log_thresholds(cell.mixture, LEVELS, n_samples=5000, seed=7)
    np.testing.assert_array_equal(cell.log_thresholds_raw, expected)


def test_covariance_floor_keeps_step_data_from_collapsing(rng: np.random.Generator) -> None:
    delta = step_errors(rng, 800, p_zero=0.4)  # 40 % exact zeros, the rest on a 2.5 m grid
    config = GmmConfig(reg_covar=0.25)
    mixture, _, _ = fit_mixture(delta, config)
    eig = np.linalg.eigvalsh(mixture.covs)
    assert eig.min() >= 0.25 - 1e-9, "no component may be narrower than the floor"
    assert np.all(np.isfinite(mixture.weights))
    model = model_of(delta, config)
    fresh = step_errors(rng, 4000, p_zero=0.4)
    # conformal HDR on step data: plain coverage may overshoot c (ties), never undershoot
    assert np.all(observed(model, fresh) >= LEVELS - 0.03)


def test_outliers_get_one_broad_component_not_spikes(rng: np.random.Generator) -> None:
    inliers = rng.multivariate_normal([0, 0], [[2.0, 0.0], [0.0, 0.3]], 245)
    far = np.array([[-300.0, -280.0], [270.0, -260.0], [240.0, 1.0], [-150.0, 2.0], [90.0, 0.0]])
    delta = np.concatenate([inliers, far])
    mixture, _, _ = fit_mixture(delta, GmmConfig(n_components=3))
    support = mixture.weights * delta.shape[0]
    broad = np.argmax(np.linalg.det(mixture.covs))
    assert np.linalg.det(mixture.covs[broad]) > 1e6
    np.testing.assert_allclose(mixture.means[broad], 0.0)
    others = np.delete(np.arange(mixture.n_components), broad)
    assert np.all(support[others] >= 10), "every EM component is backed by data"


@pytest.mark.parametrize(
    ("truth", "k"), [("single", 1), ("three", 3)], ids=["one-gaussian", "three-separated"]
)
def test_bic_chooses_the_number_of_components(rng: np.random.Generator, truth: str, k: int) -> None:
    if truth == "single":
        pts = rng.multivariate_normal([0, 0], [[2.0, 0.3], [0.3, 0.5]], 1500)
    else:
        sep = replace(TRUE, means=TRUE.means * 6)
        pts = sample_mixture(sep, 1500, rng)
    config = GmmConfig(n_components=4, select="bic", tail_component=False)
    mixture, _, _ = fit_mixture(pts, config)
    assert mixture.n_components == k


def test_mixture_means_rotate_to_the_map_frame(rng: np.random.Generator) -> None:
    model = model_of(sample_mixture(TRUE, 800, rng), GmmConfig(tail_component=False))
    ego = model.cells[POOLED][0].mixture
    for heading in (0.0, np.pi / 2, np.pi, -np.pi / 2):
        u = model.predict(10, heading)
        np.testing.assert_allclose(u.mixture.means, ego_to_map(ego.means, heading), atol=1e-12)
        np.testing.assert_allclose(u.mixture.weights, ego.weights)
        assert u.bounds is None and u.log_thresholds is not None
    north = model.predict(10, np.pi / 2).mixture
    np.testing.assert_allclose(north.means[:, 0], -ego.means[:, 1], atol=1e-12)
    np.testing.assert_allclose(north.covs[:, 1, 1], ego.covs[:, 0, 0], atol=1e-12)


def test_probability_within_a_radius_matches_the_mixture(rng: np.random.Generator) -> None:
    model = model_of(
        sample_mixture(TRUE, 1500, rng), GmmConfig(tail_component=False, reg_covar=1e-3)
    )
    fresh = sample_mixture(TRUE, 20_000, rng)
    norms = np.hypot(fresh[:, 0], fresh[:, 1])
    for r in (1.0, 3.0, 6.0):
        assert model.predict(10, 0.0, radius=r).prob_within == pytest.approx(
            np.mean(norms <= r), abs=0.03
        )


def test_shrunk_cells_are_resampled_deterministically(rng: np.random.Generator) -> None:
    delta = rng.normal(size=(300, 2))
    w = np.where(np.arange(300) < 100, 3.0, 1.0)
    cell = CellSample(delta, w, 100, 0.6)
    a, b = fit_points(cell, 4000, 0), fit_points(cell, 4000, 0)
    np.testing.assert_array_equal(a, b)
    assert a.shape[0] == round(cell.n_effective)
    assert np.mean(np.isin(a[:, 0], delta[:100, 0])) == pytest.approx(0.6, abs=0.02)


# ---------------------------------------------------------------- the wrong-place floor


def test_wrong_place_floors_are_jeffreys_rates_non_increasing_in_n_kpm() -> None:
    from app.domain.error_model.mixture_fit import wrong_place_floors

    rng = np.random.default_rng(0)
    err = rng.normal(scale=1.0, size=(400, 2))
    bins = np.repeat([0, 1, 2, 3], 100)
    err[[0, 1, 2, 3, 150, 320]] = [[300.0, 0.0]] * 6  # 4 far in bin 0, 1 in bin 1, 1 in bin 3
    floors = wrong_place_floors(err, bins, 4, floor=0.25)
    rates = [f.rate for f in floors]
    assert rates[0] == pytest.approx(4.5 / 101)
    # bins 1..3 raw (1.5, 0.5, 1.5) / 101 violate the order: bin 2 is raised to bin 3's
    # rate (never lowered: bin 3's own wrong place keeps its weight, as bounds do)
    assert rates[1] == pytest.approx(1.5 / 101)
    assert rates[2] == pytest.approx(rates[3]) == pytest.approx(1.5 / 101)
    np.testing.assert_allclose(floors[0].cov, np.eye(2) * 300.0**2 / 2)  # isotropic
    clean = wrong_place_floors(err[10:100], bins[:90] * 0, 1, floor=0.25)[0]
    assert clean.rate == pytest.approx(0.5 / 91)  # none seen: still not zero
    assert clean.cov[0, 0] > 100.0**2  # far beyond the errors


def test_a_clean_cell_gets_the_floor_and_keeps_its_covariance(rng: np.random.Generator) -> None:
    from app.domain.error_model.gmm import GmmBinModel
    from app.domain.error_model.mixture_fit import WrongPlaceFloor

    delta = sample_mixture(TRUE, 2000, rng)
    cell = CellSample.unweighted(delta)
    floor = WrongPlaceFloor(0.01, np.eye(2) * 200.0**2)
    plain = fit_gmm_cell(cell, LEVELS, GmmConfig())
    floored = fit_gmm_cell(cell, LEVELS, GmmConfig(), floor, strength=10.0)
    assert plain.floor_weight == 0.0
    assert floored.floor_weight == pytest.approx(10.0 * 0.01 / (2000 + 10.0), rel=1e-6)
    assert floored.mixture.n_components == plain.mixture.n_components + 1
    np.testing.assert_allclose(floored.mixture.covs[-1], floor.cov)
    np.testing.assert_allclose(floored.second_moment, plain.second_moment, rtol=1e-9)
    # the regions of ordinary errors are the same; a 300 m error is now the floor's
    np.testing.assert_allclose(
        floored.log_thresholds_conformal[:-1], plain.log_thresholds_conformal[:-1], atol=0.05
    )
    back = GmmBinModel.from_dict(floored.to_dict())
    assert back.floor_weight == floored.floor_weight
    np.testing.assert_array_equal(back.second_moment, floored.second_moment)
    old = {k: v for k, v in plain.to_dict().items() if k != "floor_weight"}
    assert GmmBinModel.from_dict(old).floor_weight == 0.0  # files from before
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="floor_weight"):
            GmmBinModel.from_dict({**floored.to_dict(), "floor_weight": bad})


def test_a_cell_with_its_own_wrong_places_gets_no_second_floor(rng: np.random.Generator) -> None:
    from app.domain.error_model.mixture_fit import WrongPlaceFloor

    delta = sample_mixture(TRUE, 2000, rng)
    delta[:60] = rng.normal(scale=250.0, size=(60, 2))  # 3 % wrong places of its own
    cell = fit_gmm_cell(CellSample.unweighted(delta), LEVELS, GmmConfig(),
                        WrongPlaceFloor(0.01, np.eye(2) * 200.0**2), strength=10.0)  # fmt: skip
    assert cell.floor_weight == 0.0
    assert np.max(np.trace(cell.mixture.covs, axis1=1, axis2=2)) > 0.25 * 2 * 200.0**2


def test_configs_from_before_the_floor_read_without_it() -> None:
    d = GmmConfig().to_dict()
    assert d["wrong_place_floor"] is True
    del d["wrong_place_floor"]
    assert GmmConfig.from_dict(d).wrong_place_floor is False


def test_a_one_point_cell_fits_one_floored_component() -> None:
    # a shrunk cell with n_eff ~ 1 is resampled to one point (a map of a few dozen frames)
    mixture, converged, _ = fit_mixture(np.array([[-0.06, 1.35]]), GmmConfig())
    assert converged and mixture.n_components == 1
    assert np.allclose(mixture.means, [[-0.06, 1.35]])
    assert np.allclose(mixture.covs[0], GmmConfig().reg_covar * np.eye(2))
