"""Fitting configuration of the error models (plain arguments, not app Settings).

The CLI / services translate ``app.config.Settings`` into an :class:`ErrorModelConfig`;
the fitted file stores ``to_dict()`` so every model says how it was made.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from app.domain.error_model.base import DEFAULT_LEVELS, ErrorModelFormatError, check_levels
from app.domain.error_model.binning import BinningConfig
from app.domain.error_model.gaussian import GaussianConfig
from app.domain.error_model.gmm import GmmConfig
from app.domain.error_model.groups import check_grouping

FIT_ON = ("db", "query")
RECORD_SOURCES = ("winners", "pairs")


@dataclass(frozen=True, slots=True)
class ErrorModelConfig:
    """How ``fit_error_models`` builds one model per traversal.

    Attributes
    ----------
    fit_on : "db" (product default): the model of traversal m is fitted on the records
        whose *database* is m, which is the model used when a fix comes from m.
        "query": the paper's literal reading, fitted on the records where m is the
        *query* against every other traversal.
    grouping : group covariate (see ``groups.py``), None for (traversal, n_kpm) only
    records : which cross-validation records are fitted. "winners" (default): for
        every query frame, the pair whose database traversal won among all the other
        database traversals (most inliers), as the service picks it; a model is then
        fitted on the fixes its traversal actually wins, with the selection effect of
        the max-over-traversals included. "pairs": every ordered pair (q, m) on its
        own, the paper's records, which also hold the m a query would never pick
        (another lane, another condition) and so overstate the error of the winners.
    shrinkage_strength : kappa, in pseudo-records: a group cell with n own records
        gives them weight n / (n + kappa) and borrows the rest (see ``fit.py``)
    pair_correlation : rho, the share of the error variance shared by all records of
        one (query, database) traversal pair; n own records from pairs of n_p records
        count as sum n_p / (1 + (n_p - 1) rho) independent ones in the shrinkage.
        None (default): estimated from the records when fitting (``fit.pair_correlation``)
        and stored resolved; 0: records independent (files from before the option)
    gmm : None skips the GMM (Gaussian model only)
    """

    binning: BinningConfig = field(default_factory=BinningConfig)
    gaussian: GaussianConfig = field(default_factory=GaussianConfig)
    gmm: GmmConfig | None = field(default_factory=GmmConfig)
    levels: tuple[float, ...] = DEFAULT_LEVELS
    fit_on: str = "db"
    records: str = "winners"
    grouping: str | None = "pair_kind"
    shrinkage_strength: float = 10.0
    pair_correlation: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", tuple(float(c) for c in check_levels(self.levels)))
        if self.fit_on not in FIT_ON:
            raise ValueError(f"fit_on must be one of {FIT_ON}, got {self.fit_on!r}")
        if self.records not in RECORD_SOURCES:
            raise ValueError(f"records must be one of {RECORD_SOURCES}, got {self.records!r}")
        check_grouping(self.grouping)
        if self.shrinkage_strength < 0:
            raise ValueError("shrinkage_strength must be >= 0")
        if self.pair_correlation is not None and not 0.0 <= self.pair_correlation <= 1.0:
            raise ValueError(f"pair_correlation must be in [0, 1], got {self.pair_correlation}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "binning": self.binning.to_dict(),
            "gaussian": self.gaussian.to_dict(),
            "gmm": None if self.gmm is None else self.gmm.to_dict(),
            "levels": list(self.levels),
            "fit_on": self.fit_on,
            "records": self.records,
            "grouping": self.grouping,
            "shrinkage_strength": self.shrinkage_strength,
            "pair_correlation": self.pair_correlation,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ErrorModelConfig:
        try:
            return cls(
                binning=BinningConfig.from_dict(d["binning"]),
                gaussian=GaussianConfig.from_dict(d["gaussian"]),
                gmm=None if d["gmm"] is None else GmmConfig.from_dict(d["gmm"]),
                levels=tuple(d["levels"]),
                fit_on=d["fit_on"],
                records=d.get("records", "pairs"),  # files from before the option
                grouping=d["grouping"],
                shrinkage_strength=float(d["shrinkage_strength"]),
                # files from before the option were fitted with independent records
                pair_correlation=_optional_float(d.get("pair_correlation", 0.0)),
            )
        except KeyError as exc:
            raise ErrorModelFormatError(f"config: missing field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ErrorModelFormatError(f"config: {exc}") from exc


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)
