from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from app.domain.condition import (
    FEATURE_NAMES,
    ConditionClassifier,
    ConditionModelError,
    image_statistics,
)


def _scene(rng: np.random.Generator, condition: str) -> np.ndarray:
    base = rng.integers(0, 255, (48, 64, 3)).astype(np.float32)
    base = cv2.resize(base, (640, 480), interpolation=cv2.INTER_CUBIC)
    if condition == "night":
        img = base * 0.15 + rng.normal(0, 6, base.shape)
    elif condition == "snow":
        img = 170 + 0.3 * base
    else:
        img = base
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16], ids=["8bit", "16bit"])
def test_statistics_shape_and_depth_invariance(rng: np.random.Generator, dtype) -> None:
    img8 = _scene(rng, "sunny")
    img = img8 if dtype == np.uint8 else img8.astype(np.uint16) * 257
    s = image_statistics(img)
    assert s.shape == (len(FEATURE_NAMES),) and np.all(np.isfinite(s))
    np.testing.assert_allclose(s, image_statistics(img8), atol=0.02)
    assert image_statistics(cv2.cvtColor(img8, cv2.COLOR_BGR2GRAY)).shape == s.shape


def test_classifier_separates_conditions_and_round_trips(rng: np.random.Generator) -> None:
    conds = ["sunny", "night", "snow"]
    X = np.array([image_statistics(_scene(rng, c)) for c in conds for _ in range(20)])
    y = [c for c in conds for _ in range(20)]
    clf = ConditionClassifier.fit(X, y)
    Xt = np.array([image_statistics(_scene(rng, c)) for c in conds for _ in range(5)])
    yt = [c for c in conds for _ in range(5)]
    assert clf.predict(Xt) == yt
    p = clf.probabilities(Xt)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    back = ConditionClassifier.from_dict(json.loads(json.dumps(clf.to_dict())))
    np.testing.assert_array_equal(back.probabilities(Xt), p)


def test_single_condition_predicts_it(rng: np.random.Generator) -> None:
    X = np.array([image_statistics(_scene(rng, "sunny")) for _ in range(4)])
    clf = ConditionClassifier.fit(X, ["day"] * 4)
    assert clf.predict(X[:2]) == ["day", "day"]


def test_newer_or_foreign_file_refused(rng: np.random.Generator) -> None:
    X = np.array([image_statistics(_scene(rng, c)) for c in ["sunny", "night"] for _ in range(3)])
    d = ConditionClassifier.fit(X, ["a"] * 3 + ["b"] * 3).to_dict()
    with pytest.raises(ConditionModelError, match="newer"):
        ConditionClassifier.from_dict(dict(d, format_version=99))
    with pytest.raises(ConditionModelError, match="not a condition"):
        ConditionClassifier.from_dict({"format": "x"})
