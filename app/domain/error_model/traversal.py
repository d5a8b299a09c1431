"""One traversal's fitted error models and their versioned JSON file.

File layout (``to_dict``; human-readable, one per traversal)::

    {"format": "credloc.error_model", "kind": "traversal_error_model",
     "format_version": 1, "traversal": "...", "fitted_at": "<caller's timestamp>",
     "config": {...ErrorModelConfig...},
     "data": {record counts per partner traversal / group / bin, no-fix rate, ...},
     "gaussian": {...GaussianErrorModel...}, "gmm": {...GmmErrorModel...} | null}

Infinite bounds (levels a bin could not bound) are written as ``null``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from app.domain.error_model.base import (
    ErrorModel,
    ErrorModelFormatError,
    Uncertainty,
    check_header,
    format_header,
    reading,
)
from app.domain.error_model.binning import NkpmBinning
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.gaussian import GaussianErrorModel
from app.domain.error_model.gmm import GmmErrorModel
from app.domain.error_model.groups import group_of
from app.domain.types import FloatArray

MODEL_KINDS = ("gaussian", "gmm")


@dataclass(frozen=True, slots=True, eq=False)
class TraversalErrorModel:
    """The Gaussian (and optionally GMM) error model of one traversal, with provenance.

    ``data`` describes the fitting records (see ``fit.describe_records``); its
    ``"condition"`` is the traversal's own condition, used by :meth:`group_for`.
    """

    traversal: str
    gaussian: GaussianErrorModel
    gmm: GmmErrorModel | None
    config: ErrorModelConfig
    data: dict[str, Any]
    fitted_at: str | None = None

    def __post_init__(self) -> None:
        if self.gmm is not None and self.gmm.binning != self.gaussian.binning:
            raise ValueError("the Gaussian and GMM models must share one binning")

    @property
    def binning(self) -> NkpmBinning:
        return self.gaussian.binning

    @property
    def levels(self) -> FloatArray:
        return self.gaussian.levels

    @property
    def condition(self) -> str | None:
        c = self.data.get("condition")
        return None if c is None else str(c)

    def persistence(self, kind: str = "gaussian") -> float:
        """Share of the ``kind`` model's error covariance that persists between fixes
        (0: none recorded). Files of before the per-kind split hold one fraction (about
        the mean) for both."""
        p = self.data.get("persistence")
        if not isinstance(p, Mapping):
            return 0.0
        p = p.get(kind, p)
        return float(p.get("fraction", 0.0)) if isinstance(p, Mapping) else 0.0

    def group_for(self, query_condition: str | None) -> str | None:
        """Group label for a query of (estimated) ``query_condition``; None -> pooled."""
        return group_of(self.config.grouping, self.condition, query_condition)

    def model(self, kind: str = "gaussian") -> ErrorModel:
        if kind == "gaussian":
            return self.gaussian
        if kind == "gmm":
            if self.gmm is None:
                raise ValueError(f"traversal {self.traversal!r} was fitted without a GMM")
            return self.gmm
        raise ValueError(f"kind must be one of {MODEL_KINDS}, got {kind!r}")

    def predict(
        self,
        n_kpm: float,
        heading: float,
        *,
        kind: str = "gaussian",
        levels: Sequence[float] | None = None,
        radius: float | None = None,
        group: str | None = None,
    ) -> Uncertainty:
        """The ``kind`` model's answer for one fix (see ``ErrorModel.predict``), with the
        traversal's ``persistent_fraction``."""
        u = self.model(kind).predict(n_kpm, heading, levels=levels, radius=radius, group=group)
        return replace(u, persistent_fraction=self.persistence(kind))

    # ---------------------------------------------------------------- serialization

    def to_dict(self) -> dict[str, Any]:
        return {
            **format_header("traversal_error_model"),
            "traversal": self.traversal,
            "fitted_at": self.fitted_at,
            "config": self.config.to_dict(),
            "data": dict(self.data),
            "gaussian": self.gaussian.to_dict(),
            "gmm": None if self.gmm is None else self.gmm.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: Any) -> TraversalErrorModel:
        """Read :meth:`to_dict` output.

        Raises
        ------
        ErrorModelFormatError
            a broken file (missing / malformed fields, inconsistent shapes) or one with
            a newer ``format_version`` than this code supports
        """
        check_header(d, "traversal_error_model")
        where = f"error model of traversal {d.get('traversal')!r}"
        with reading(where):
            config = ErrorModelConfig.from_dict(d["config"])
            gaussian = GaussianErrorModel.from_dict(d["gaussian"])
            gmm = None if d["gmm"] is None else GmmErrorModel.from_dict(d["gmm"])
            model = cls(str(d["traversal"]), gaussian, gmm, config, dict(d["data"]), d["fitted_at"])
        if gaussian.traversal != model.traversal:
            raise ErrorModelFormatError(
                f"{where}: its Gaussian model is for {gaussian.traversal!r}"
            )
        return model

    def to_json(self, indent: int | None = 1) -> str:
        """Strict JSON (no NaN / Infinity tokens)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> TraversalErrorModel:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ErrorModelFormatError(f"error model file is not valid JSON: {exc}") from exc
        return cls.from_dict(d)
