from __future__ import annotations

import copy
import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from app.domain.error_model.base import FORMAT_VERSION, ErrorModelFormatError
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.fit import fit_error_models
from app.domain.error_model.gmm import GmmConfig
from app.domain.error_model.groups import CROSS_CONDITION
from app.domain.error_model.synthetic import synthetic_records
from app.domain.error_model.traversal import TraversalErrorModel

CONFIG = ErrorModelConfig(gmm=GmmConfig(hdr_samples=4000))


@pytest.fixture(scope="module")
def model() -> TraversalErrorModel:
    rec = synthetic_records(np.random.default_rng(3), {"a": "day", "b": "day", "c": "night"}, 150)
    return fit_error_models(rec, CONFIG, fitted_at="2025-06-01T12:00:00Z", traversals=["a"])["a"]


def test_round_trip_is_exact(model: TraversalErrorModel) -> None:
    text = model.to_json()
    assert "Infinity" not in text and "NaN" not in text  # strict JSON
    back = TraversalErrorModel.from_json(text)
    assert back.to_json() == text
    assert back.config == model.config and back.fitted_at == model.fitted_at
    for kind in ("gaussian", "gmm"):
        for n_kpm, heading, group in [
            (5, 0.3, None),
            (150, -2.0, CROSS_CONDITION),
            (5000, 3.0, "x"),
        ]:
            u = model.predict(n_kpm, heading, kind=kind, radius=3.0, group=group)
            v = back.predict(n_kpm, heading, kind=kind, radius=3.0, group=group)
            np.testing.assert_array_equal(u.covariance, v.covariance)
            np.testing.assert_array_equal(u.mixture.means, v.mixture.means)
            np.testing.assert_array_equal(u.mixture.weights, v.mixture.weights)
            np.testing.assert_array_equal(u.equivalent_radii, v.equivalent_radii)
            assert u.status == v.status and u.prob_within == v.prob_within
            assert u.provenance == v.provenance


def test_file_describes_its_data(model: TraversalErrorModel) -> None:
    d = json.loads(model.to_json())
    assert d["format"] == "credloc.error_model" and d["format_version"] == FORMAT_VERSION
    assert d["fitted_at"] == "2025-06-01T12:00:00Z"
    assert set(d["data"]["per_partner"]) == {"b", "c"}
    assert d["config"]["grouping"] == "pair_kind"
    assert d["gaussian"]["binning"]["lower_edges"][0] == 0.0
    # levels without enough samples are written as null, not as a made-up number
    pairs = [
        (b, s)
        for cell in d["gaussian"]["groups"]["*"]
        for b, s in zip(cell["bounds"], cell["status"], strict=True)
    ]
    assert any(s == "insufficient" for _, s in pairs)  # 0.997 needs >= 333 records in a bin
    assert all((b is None) == (s == "insufficient") for b, s in pairs)


def _newer_top(d: dict[str, Any]) -> None:
    d["format_version"] = FORMAT_VERSION + 1


def _newer_nested(d: dict[str, Any]) -> None:
    d["gmm"]["format_version"] = FORMAT_VERSION + 1


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_newer_top, "newer than the supported"),
        (_newer_nested, "newer than the supported"),
        (lambda d: d.pop("gaussian"), "missing field 'gaussian'"),
        (lambda d: d["gaussian"].pop("groups"), "missing field 'groups'"),
        (
            lambda d: d["gaussian"]["groups"]["*"][0].__setitem__("bounds", [1.0]),
            "bounds must have shape",
        ),
        (
            lambda d: d["gaussian"]["groups"]["*"][0].__setitem__(
                "status", ["ok"] * 20 + ["great"]
            ),
            "unknown status 'great'",
        ),
        (lambda d: d["gmm"]["groups"]["*"].pop(), "cells for"),
        (lambda d: d.__setitem__("format", "something-else"), "not a credloc.error_model file"),
        (lambda d: d.__setitem__("kind", "gaussian_error_model"), "expected kind"),
        (lambda d: d["config"].__setitem__("fit_on", "sideways"), "fit_on must be one of"),
        (lambda d: d["config"].__setitem__("pair_correlation", 1.5), "pair_correlation must be"),
        (
            lambda d: d["gaussian"]["binning"].__setitem__("lower_edges", [0, 5, 1]),
            "strictly increasing",
        ),
    ],
    ids=[
        "newer-file",
        "newer-section",
        "no-gaussian",
        "no-groups",
        "short-bounds",
        "bad-status",
        "missing-bin",
        "foreign-format",
        "wrong-kind",
        "bad-config",
        "bad-rho",
        "bad-binning",
    ],  # fmt: skip
)
def test_broken_or_newer_files_are_refused(
    model: TraversalErrorModel, edit: Callable[[dict[str, Any]], Any], message: str
) -> None:
    d = copy.deepcopy(model.to_dict())
    edit(d)
    with pytest.raises(ErrorModelFormatError, match=message):
        TraversalErrorModel.from_dict(d)


def test_the_fitted_pair_correlation_is_stored_and_old_files_read_as_independent(
    model: TraversalErrorModel,
) -> None:
    d = copy.deepcopy(model.to_dict())
    rho = d["config"]["pair_correlation"]
    assert isinstance(rho, float) and 0.0 <= rho <= 1.0  # resolved at fit time, not None
    del d["config"]["pair_correlation"]  # a file written before the option
    assert TraversalErrorModel.from_dict(d).config.pair_correlation == 0.0


def test_not_json_is_refused() -> None:
    with pytest.raises(ErrorModelFormatError, match="not valid JSON"):
        TraversalErrorModel.from_json("{truncated")
    with pytest.raises(ErrorModelFormatError, match="expected a JSON object"):
        TraversalErrorModel.from_json("[1, 2]")


def test_a_file_of_format_1_reads_without_the_wrong_place_floor(
    model: TraversalErrorModel,
) -> None:
    d = json.loads(model.to_json())
    cells = [c for cs in d["gmm"]["groups"].values() for c in cs]
    assert any(c["floor_weight"] > 0 for c in cells)  # this fit has floors

    def as_format_1(node: Any) -> None:  # what a credloc of format 1 wrote
        if isinstance(node, dict):
            if "format_version" in node:
                node["format_version"] = 1
            node.pop("floor_weight", None)
            for v in node.values():
                as_format_1(v)
        elif isinstance(node, list):
            for v in node:
                as_format_1(v)

    old = copy.deepcopy(d)
    as_format_1(old)
    old["config"]["gmm"].pop("wrong_place_floor")
    back = TraversalErrorModel.from_json(json.dumps(old))
    assert back.config.gmm is not None and back.config.gmm.wrong_place_floor is False
    assert back.gmm is not None
    assert all(c.floor_weight == 0.0 for cs in back.gmm.cells.values() for c in cs)


def test_a_file_of_format_2_reads_without_the_wrong_place_rate(
    model: TraversalErrorModel,
) -> None:
    d = json.loads(model.to_json())
    cells = [c for cs in d["gaussian"]["groups"].values() for c in cs]
    assert all(c["wrong_place_rate"] > 0 for c in cells)  # this fit separates them

    def as_format_2(node: Any) -> None:  # what a credloc of format 2 wrote
        if isinstance(node, dict):
            if "format_version" in node:
                node["format_version"] = 2
            node.pop("wrong_place_rate", None)
            node.pop("wrong_place_var", None)
            for v in node.values():
                as_format_2(v)
        elif isinstance(node, list):
            for v in node:
                as_format_2(v)

    old = copy.deepcopy(d)
    as_format_2(old)
    old["config"]["gaussian"].pop("separate_wrong_places")
    back = TraversalErrorModel.from_json(json.dumps(old))
    assert back.config.gaussian.separate_wrong_places is False
    u = back.gaussian.predict(100, 0.0)
    assert u.wrong_place_prob == 0.0 and u.wrong_place_cov() is None
