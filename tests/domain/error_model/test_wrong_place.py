"""The Gaussian model keeps wrong places apart from the noise: R from the right-place
errors, the wrong-place probability beside it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.error_model.binning import BinningConfig
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.fit import fit_error_models
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.synthetic import SyntheticErrorSpec, synthetic_records
from app.domain.error_model.wrong_place import cell_wrong_place_rate, right_place_radius

THREE = {"a": "day", "b": "day", "c": "night"}
# fixed-width bins, so adding records cannot move the bin edges
CONFIG = ErrorModelConfig(gmm=None, binning=BinningConfig(kind="fixed", width=150.0, max_bins=4))
CLEAN = SyntheticErrorSpec(outlier_rate_max=0.0, outlier_rate_min=0.0)


def with_outliers(rec: ErrorRecords, rng: np.random.Generator, db: str, share: float):
    """``rec`` plus wrong-place records (50-300 m away) for database ``db``, ``share`` of
    its fixes in every bin."""
    mine = np.flatnonzero((rec.db_traversal == db) & (rec.status == "ok"))
    pick = rng.choice(mine, size=int(share * mine.size), replace=False)
    ang = rng.uniform(0, 2 * np.pi, pick.size)
    far = rng.uniform(50, 300, pick.size)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    extra = rec.select(pick)
    extra = replace(extra, err_ego=far)

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(rec, name), getattr(extra, name)])

    return ErrorRecords(**{k: cat(k) for k in ("n_kpm", "err_ego", "db_traversal",
                                                "query_traversal", "db_condition",
                                                "query_condition", "status")})  # fmt: skip


@pytest.fixture(scope="module")
def clean() -> ErrorRecords:
    return synthetic_records(np.random.default_rng(0), THREE, 300, CLEAN)


def covs(models, kind: str = "cov"):
    g = models["a"].gaussian
    return {(grp, b): getattr(c, kind) for grp, cs in g.cells.items() for b, c in enumerate(cs)}


def test_outliers_added_to_a_bin_leave_the_spf_covariance_unchanged(clean: ErrorRecords) -> None:
    dirty = with_outliers(clean, np.random.default_rng(1), "a", 0.1)
    before = fit_error_models(clean, CONFIG, traversals=["a"])
    after = fit_error_models(dirty, CONFIG, traversals=["a"])
    for key, cov in covs(before).items():
        np.testing.assert_allclose(covs(after)[key], cov, rtol=1e-12, err_msg=str(key))
    # the outliers went into the wrong-place probability instead
    rate_before = [c.wrong_place_rate for c in before["a"].gaussian.cells["*"]]
    rate_after = [c.wrong_place_rate for c in after["a"].gaussian.cells["*"]]
    # (10 % of each bin's fixes added, shrunk toward the map's rate; the clean records'
    # own rate is that of their tail beyond far_factor x the median: 0.17 in bin 0)
    assert all(r1 > r0 + 0.04 for r0, r1 in zip(rate_before, rate_after, strict=True))
    assert all(0.05 < r < 0.3 for r in rate_after)
    u = after["a"].gaussian.predict(200, 0.3)
    assert u.wrong_place_prob == rate_after[1]
    assert np.sqrt(u.wrong_place_var) > 50.0  # the spread of the wrong places, not the noise


def test_without_the_separation_one_outlier_in_ten_sets_the_width(clean: ErrorRecords) -> None:
    paper = replace(CONFIG, gaussian=replace(CONFIG.gaussian, separate_wrong_places=False))
    dirty = with_outliers(clean, np.random.default_rng(1), "a", 0.1)
    before = covs(fit_error_models(clean, paper, traversals=["a"]))
    after = covs(fit_error_models(dirty, paper, traversals=["a"]))
    widened = [np.trace(after[k]) / np.trace(before[k]) for k in before if k[0] == "*"]
    assert min(widened) > 10.0  # what the paper's R does: outliers at c_R = 0.95 count


def test_rates_fall_with_n_kpm_and_follow_the_records() -> None:
    rec = synthetic_records(np.random.default_rng(2), THREE, 600)  # outliers fall with n_kpm
    g = fit_error_models(rec, CONFIG, traversals=["a"])["a"].gaussian
    rates = np.array([c.wrong_place_rate for c in g.cells["*"]])
    assert np.all(np.diff(rates) <= 0)  # raised to non-increasing, as the bounds
    ok = rec.only_ok()
    g_cfg = CONFIG.gaussian
    radius = right_place_radius(np.hypot(*ok.err_ego.T), g_cfg.cov_floor, g_cfg.far_factor)
    mine = ok.select(ok.db_traversal == "a")
    low = mine.n_kpm < 150
    share = float(np.mean(np.hypot(*mine.err_ego[low].T) > radius))
    assert rates[0] == pytest.approx(share, abs=0.03)  # bin 0's own share, lightly shrunk


def test_a_cell_without_wrong_places_keeps_the_maps_rate_shrunk_by_its_evidence() -> None:
    assert cell_wrong_place_rate(0.0, 90.0, 0.05, 10.0) == pytest.approx(0.005)
    assert cell_wrong_place_rate(0.2, 90.0, 0.05, 10.0) == pytest.approx(0.185)
    assert cell_wrong_place_rate(0.0, 0.0, 0.05, 10.0) == pytest.approx(0.05)
