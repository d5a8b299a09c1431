"""The error models a replica serves: one committed version, loaded whole.

``ErrorModelSet`` holds a model per database traversal plus the query-condition
classifier, read from a version the store (``app/storage/model_versions.py``) has
committed; ``FixService`` asks it for each fix's uncertainty. Building a version is
the batch pipeline's job (``app/pipeline/modelbuild.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.condition import ConditionClassifier, image_statistics
from app.domain.error_model.base import Uncertainty
from app.domain.error_model.traversal import TraversalErrorModel
from app.storage.bundle import MapBundle
from app.storage.model_versions import ErrorModelStore

KINDS = ("gaussian", "gmm")


@dataclass(frozen=True)
class ErrorModelSet:
    """One committed version: a model per traversal plus the condition classifier."""

    version: str
    models: dict[str, TraversalErrorModel]
    classifier: ConditionClassifier | None
    meta: dict[str, Any]

    @classmethod
    def load(cls, store: ErrorModelStore, version: str) -> ErrorModelSet:
        meta = store.meta(version)
        models = {
            t: TraversalErrorModel.from_dict(store.read_json(version, f"{t}.json"))
            for t in meta["traversals"]
        }
        clf = None
        if (store.path(version) / "condition.json").is_file():
            clf = ConditionClassifier.from_dict(store.read_json(version, "condition.json"))
        return cls(version, models, clf, meta)

    def traversal_conditions(self) -> dict[str, str]:
        """Each modelled traversal's condition ("" when its model does not say)."""
        return {t: m.condition or "" for t, m in self.models.items()}

    def estimate_condition(self, image: npt.NDArray[Any]) -> tuple[str | None, dict[str, float]]:
        """The query's likely condition (and class probabilities) from its pixels."""
        if self.classifier is None:
            return None, {}
        p = self.classifier.probabilities(image_statistics(image))[0]
        return self.classifier.labels[int(np.argmax(p))], {
            lbl: float(v) for lbl, v in zip(self.classifier.labels, p, strict=True)
        }

    def predict(
        self,
        traversal: str,
        n_kpm: int,
        heading: float,
        condition: str | None,
        kind: str,
        levels: Sequence[float] | None = None,
        radius: float | None = None,
    ) -> Uncertainty:
        model = self.models.get(traversal)
        if model is None:
            from app.domain.errors import ModelNotReady

            raise ModelNotReady(
                f"error-model version {self.version} has no model for traversal {traversal!r}"
            )
        return model.predict(
            n_kpm,
            heading,
            kind=kind,
            levels=levels,
            radius=radius,
            group=model.group_for(condition),
        )


def load_current(bundle: MapBundle, version: str | None = None) -> ErrorModelSet | None:
    store = ErrorModelStore(bundle.error_models_dir)
    version = version or store.current()
    return None if version is None else ErrorModelSet.load(store, version)
