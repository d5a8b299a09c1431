"""The support flag at query time: from a localization's per-traversal candidates."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.fit import fit_error_models
from app.domain.error_model.records import ErrorRecords
from app.domain.types import LocalizationResult, Pose2, VerifiedCandidate
from app.services.fixes import Located, fix_support, located_to_dict, withheld
from app.services.served_models import ErrorModelSet

TRAVERSALS = {"night_1": "night", "sunny_1": "sunny", "sunny_2": "sunny", "snow_1": "snow"}


@pytest.fixture(scope="module")
def models() -> ErrorModelSet:
    """One model per traversal, errors ~ N(0, 0.5^2) m per axis."""
    rng = np.random.default_rng(0)
    parts, n = [], 800

    def text(v: str) -> np.ndarray:
        return np.full(n, v)

    for t, c in TRAVERSALS.items():
        parts.append(ErrorRecords(rng.integers(30, 400, n), rng.normal(scale=0.5, size=(n, 2)),
                                  text(t), text("q"), text(c), text(c), text("ok")))  # fmt: skip
    fitted = fit_error_models(ErrorRecords.concat(parts), ErrorModelConfig(grouping=None))
    return ErrorModelSet("v-test", fitted, None, {})


def candidate(traversal: str, y: float, n_kpm: int) -> VerifiedCandidate:
    return VerifiedCandidate(traversal, 0, f"{traversal}_0", Pose2(10.0, y, 0.0), 100, n_kpm, 0.5)


def result(*cands: VerifiedCandidate) -> LocalizationResult:
    ordered = tuple(sorted(cands, key=lambda c: -c.n_kpm))
    return LocalizationResult("ok", ordered[0], ordered)


def test_other_conditions_in_another_lane_flag_the_fix(models: ErrorModelSet) -> None:
    res = result(candidate("night_1", 0.0, 300), candidate("sunny_1", -4.5, 80),
                 candidate("sunny_2", 0.1, 40), candidate("snow_1", -4.4, 60))  # fmt: skip
    s = fix_support(res, models, "night", floor=24)
    assert s.status == "extrapolated"
    assert {v.traversal for v in s.votes} == {"sunny_1", "snow_1"}  # each condition's best


def test_agreeing_fixes_and_fixes_below_the_floor(models: ErrorModelSet) -> None:
    res = result(candidate("night_1", 0.0, 300), candidate("sunny_2", 0.2, 90),
                 candidate("snow_1", -4.4, 20))  # fmt: skip
    s = fix_support(res, models, "night", floor=24)
    assert s.status == "supported" and [v.traversal for v in s.votes] == ["sunny_2"]


def test_no_fix_on_extrapolated_withholds_the_fix_and_says_why(models: ErrorModelSet) -> None:
    res = result(candidate("night_1", 0.0, 300), candidate("sunny_1", -4.5, 80),
                 candidate("snow_1", -4.4, 60))  # fmt: skip
    s = fix_support(res, models, "night", floor=24)
    g = models.predict("night_1", 300, 0.0, "night", "gaussian")
    loc = withheld(Located(res, g, None, "night", {}, "v-test", {}, s))
    out = located_to_dict(loc)
    assert out["status"] == "no_fix" and out["uncertainty"] is None
    assert out["reason"].startswith("extrapolated:")
    assert out["support"]["status"] == "extrapolated"
    assert out["support"]["evidence"]["disagreeing"] == 2
