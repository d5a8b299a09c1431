"""Sensor error models: n_kpm (and a group covariate) -> calibrated error distribution.

Public API (imported lazily, so ``contours`` users do not pay for scikit-learn)::

    ErrorRecords                      records.py     cross-validation records (npz)
    ErrorModelConfig                  config.py      how to fit
    fit_error_models                  fit.py         records -> {traversal: TraversalErrorModel}
    TraversalErrorModel               traversal.py   Gaussian + GMM of one traversal, JSON file
    GaussianErrorModel, GmmErrorModel gaussian.py, gmm.py   the two variants (ErrorModel)
    Uncertainty, Provenance           base.py        what a query returns
    ErrorModelFormatError             base.py        broken / newer files
    group_of                          groups.py      group label of a query
    score_records                     evaluate.py    held-out records -> CoverageScores
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "ErrorRecords": "records",
    "ErrorModelConfig": "config",
    "fit_error_models": "fit",
    "TraversalErrorModel": "traversal",
    "GaussianErrorModel": "gaussian",
    "GmmErrorModel": "gmm",
    "ErrorModel": "base",
    "Uncertainty": "base",
    "Provenance": "base",
    "ErrorModelFormatError": "base",
    "POOLED": "base",
    "DEFAULT_LEVELS": "base",
    "group_of": "groups",
    "score_records": "evaluate",
}

__all__ = [
    "DEFAULT_LEVELS",
    "ErrorModel",
    "ErrorModelConfig",
    "ErrorModelFormatError",
    "ErrorRecords",
    "GaussianErrorModel",
    "GmmErrorModel",
    "POOLED",
    "Provenance",
    "TraversalErrorModel",
    "Uncertainty",
    "fit_error_models",
    "group_of",
    "score_records",
]

if TYPE_CHECKING:
    from app.domain.error_model.base import (
        DEFAULT_LEVELS,
        POOLED,
        ErrorModel,
        ErrorModelFormatError,
        Provenance,
        Uncertainty,
    )
    from app.domain.error_model.config import ErrorModelConfig
    from app.domain.error_model.evaluate import score_records
    from app.domain.error_model.fit import fit_error_models
    from app.domain.error_model.gaussian import GaussianErrorModel
    from app.domain.error_model.gmm import GmmErrorModel
    from app.domain.error_model.groups import group_of
    from app.domain.error_model.records import ErrorRecords
    from app.domain.error_model.traversal import TraversalErrorModel


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
