"""Calibration of the error models on the real Gardens Point images, leave one out.

Each traversal in turn is held out of the map (vocabulary relearned without it) and of
the error models' data (models refitted on the other two), then localized against the
other two and scored. What is asserted is what this data supports (see
docs/error_models.md for the figures and why the issue's targets are not all met
with three traversals): the report's shape, bootstrap intervals that contain the
point estimate, coverage at 0.95 not far below the nominal rate, and that the tie-aware ECE
removes the atom at zero that inflates the plain ECE.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from app.evaluation.calibration import evaluate_calibration

pytestmark = [pytest.mark.realdata, pytest.mark.slow]
TRAVERSALS = ("day_left", "day_right", "night_right")


@pytest.fixture(scope="module")
def reports(gardens_point_held_out: Callable[[str], Path]) -> dict[str, dict]:
    return {q: evaluate_calibration(gardens_point_held_out(q), [q])[q] for q in TRAVERSALS}


@pytest.mark.parametrize("query", TRAVERSALS)
def test_held_out_calibration_report(reports: dict[str, dict], query: str) -> None:
    r = reports[query]
    print(f"\n{query}: " + json.dumps({k: {m: r[k][m] for m in ("ece", "ece_tie_aware", "coverage")}
                                        for k in ("gaussian", "gmm")}))  # fmt: skip
    assert r["n"] >= 90  # of 120 queries, the rest are no_fix
    for kind in ("gaussian", "gmm"):
        m = r[kind]
        lo, hi = m["ece_ci"]
        assert lo <= m["ece"] <= hi
        lo, hi = m["ece_tie_aware_ci"]
        assert lo <= m["ece_tie_aware"] <= hi
        # measured 0.83-1.00: day_left's cross-walkway pairs never occur among the
        # two traversals the models are fitted on (docs/error_models.md)
        assert 0.80 <= m["coverage"]["0.95"] <= 1.0
        assert m["coverage"]["0.68"] <= m["coverage"]["0.95"] <= m["coverage"]["0.997"]
        assert m["ece"] <= 0.25 and m["ece_tie_aware"] <= 0.25
    assert "paper_literal" in r and set(r["paper_literal"]) == {"gaussian", "gmm"}


def test_tie_aware_ece_is_not_worse_on_average(reports: dict[str, dict]) -> None:
    """Ties at zero only ever inflate the plain figure (on average over traversals)."""
    for kind in ("gaussian", "gmm"):
        plain = sum(reports[q][kind]["ece"] for q in TRAVERSALS)
        tie = sum(reports[q][kind]["ece_tie_aware"] for q in TRAVERSALS)
        assert tie <= plain + 0.03
