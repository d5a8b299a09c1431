"""Estimate an image's capture condition (day, night, snow, ...) from global statistics.

The error models can be conditioned on the *query's* condition (a night query matched
against a day traversal errs differently from a day query), but a query arrives
without a label. Cheap photometric statistics separate the conditions a map was
recorded in well: a multinomial logistic regression over them is learned from the
map's own labelled traversals and stored with the error models.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray

CONDITION_FORMAT_VERSION = 1
_SIDE = 160  # statistics are computed on a small copy: the cost is negligible per query
FEATURE_NAMES = (
    "mean", "std", "p05", "p25", "p50", "p75", "p95", "dark", "bright",
    "sat_mean", "sat_std", "grad", "lap_noise", "lower_minus_upper",
)  # fmt: skip


class ConditionModelError(ValueError):
    pass


def image_statistics(image: npt.NDArray[Any]) -> FloatArray:
    """Photometric statistics (len(FEATURE_NAMES),) of a grey or BGR image (any size/depth)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        scale = 255.0 / max(float(np.iinfo(img.dtype).max) if img.dtype.kind in "ui" else 1.0, 1e-9)
        img = np.clip(img.astype(np.float32) * scale, 0, 255).astype(np.uint8)
    f = _SIDE / max(img.shape[:2])
    if f < 1.0:
        img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    if img.ndim == 3 and img.shape[2] >= 3:
        grey = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
        sat = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2HSV)[:, :, 1].astype(np.float64) / 255.0
    else:
        grey = img.reshape(img.shape[0], img.shape[1])
        sat = np.zeros(grey.shape)
    g = grey.astype(np.float64) / 255.0
    pct = np.percentile(g, [5, 25, 50, 75, 95])
    gx, gy = np.gradient(g)
    lap = cv2.Laplacian(grey, cv2.CV_64F) / 255.0
    h = g.shape[0] // 2
    return np.array(
        [g.mean(), g.std(), *pct, (g < 0.1).mean(), (g > 0.9).mean(), sat.mean(), sat.std(),
         np.hypot(gx, gy).mean(), np.median(np.abs(lap)), g[h:].mean() - g[:h].mean()]
    )  # fmt: skip


@dataclass(frozen=True)
class ConditionClassifier:
    """Multinomial logistic regression on standardised :func:`image_statistics`."""

    labels: tuple[str, ...]
    mean: FloatArray
    scale: FloatArray
    coef: FloatArray  # (n_labels, n_features); one row of zeros when only one label
    intercept: FloatArray
    train_accuracy: float

    @classmethod
    def fit(cls, features: FloatArray, labels: Sequence[str], seed: int = 0) -> ConditionClassifier:
        from sklearn.linear_model import LogisticRegression

        X = np.asarray(features, dtype=np.float64)
        y = np.asarray(labels)
        classes = tuple(sorted(set(y.tolist())))
        mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-9
        Z = (X - mean) / scale
        if len(classes) == 1:
            zeros = np.zeros((1, X.shape[1]))
            return cls(classes, mean, scale, zeros, np.zeros(1), 1.0)
        lr = LogisticRegression(C=1.0, max_iter=2000, random_state=seed).fit(Z, y)
        coef, intercept = lr.coef_, lr.intercept_
        if len(classes) == 2:  # sklearn gives one row for two classes: make it symmetric
            coef = np.vstack([-coef[0] / 2, coef[0] / 2])
            intercept = np.array([-intercept[0] / 2, intercept[0] / 2])
        acc = float(np.mean(lr.predict(Z) == y))
        return cls(classes, mean, scale, coef, intercept, acc)

    def probabilities(self, features: FloatArray) -> FloatArray:
        Z = (np.atleast_2d(features) - self.mean) / self.scale
        logits = Z @ self.coef.T + self.intercept
        logits -= logits.max(axis=1, keepdims=True)
        p = np.exp(logits)
        return np.asarray(p / p.sum(axis=1, keepdims=True))

    def predict(self, features: FloatArray) -> list[str]:
        return [self.labels[i] for i in np.argmax(self.probabilities(features), axis=1)]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "credloc-condition-classifier",
            "format_version": CONDITION_FORMAT_VERSION,
            "features": list(FEATURE_NAMES),
            "labels": list(self.labels),
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "coef": self.coef.tolist(),
            "intercept": self.intercept.tolist(),
            "train_accuracy": self.train_accuracy,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ConditionClassifier:
        if d.get("format") != "credloc-condition-classifier":
            raise ConditionModelError("not a condition classifier file")
        if int(d.get("format_version", 0)) > CONDITION_FORMAT_VERSION:
            raise ConditionModelError(
                f"condition classifier format {d['format_version']} is newer than supported "
                f"({CONDITION_FORMAT_VERSION})"
            )
        if list(d.get("features", [])) != list(FEATURE_NAMES):
            raise ConditionModelError("condition classifier was fitted on other statistics")
        try:
            return cls(
                tuple(d["labels"]), np.asarray(d["mean"]), np.asarray(d["scale"]),
                np.asarray(d["coef"]), np.asarray(d["intercept"]), float(d["train_accuracy"]),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            raise ConditionModelError(f"malformed condition classifier ({exc!r})") from exc
