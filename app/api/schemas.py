"""Pydantic models of the HTTP interface (the domain never sees them)."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

CONFIDENCE_DEFAULT = (0.68, 0.95, 0.997)


def _check_cov(c: list[list[float]]) -> list[list[float]]:
    a = np.asarray(c, dtype=float)
    if a.shape != (2, 2) or not np.all(np.isfinite(a)):
        raise ValueError("covariance must be a finite 2x2 matrix")
    if not np.allclose(a, a.T, atol=1e-9 * max(1.0, float(np.abs(a).max()))):
        raise ValueError("covariance must be symmetric")
    if np.linalg.eigvalsh(a).min() <= 0:
        raise ValueError("covariance must be positive definite")
    return c


class XY(BaseModel):
    x: float = Field(allow_inf_nan=False)
    y: float = Field(allow_inf_nan=False)


class MixtureComponent(BaseModel):
    weight: float = Field(gt=0.0, le=1.0)
    mean: list[float] = Field(min_length=2, max_length=2, description="error mean (m), map frame")
    covariance: list[list[float]]
    wrong_place: bool = Field(
        False,
        description="the map's wrong-place floor (as /v1/localize marks it): fused, but left "
        "out of the covariance a fix without one gets",
    )

    _cov = field_validator("covariance")(_check_cov)


class OdometryIn(BaseModel):
    speed: float | None = Field(None, allow_inf_nan=False, description="m/s")
    speed_std: float = Field(0.5, gt=0)
    yaw_rate: float | None = Field(None, allow_inf_nan=False, description="rad/s")
    yaw_rate_std: float = Field(0.05, gt=0)


class SessionOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    preset: Literal["car", "pedestrian"] = "car"
    chi2_level: float | None = Field(None, gt=0.0, lt=1.0)
    reject_outliers: bool | None = None
    restart_after: int | None = Field(
        None,
        ge=0,
        le=1000,
        description="restart the filter from the fix that makes this many in a row fail "
        "the chi-square gate (0: never; default: the service's, 10)",
    )
    gsf_components: int | None = Field(None, ge=1, le=16)
    model: Literal["gaussian", "gmm"] | None = Field(
        None,
        description="error model that feeds the filter (default: gaussian for spf, gmm for gsf)",
    )


class SessionCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"vehicle_id": "car-17", "filter": "gsf", "options": {"preset": "car"}}]
        },
    )
    vehicle_id: str = Field(min_length=1, max_length=200)
    filter: Literal["spf", "gsf"] = "spf"
    options: SessionOptions = SessionOptions()


class FixIn(BaseModel):
    """A fix computed elsewhere: position plus its error covariance and/or mixture."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "timestamp": 12.5,
                    "position": {"x": 103.2, "y": -4.1},
                    "covariance": [[1.2, 0.1], [0.1, 0.4]],
                    "heading": 1.57,
                }
            ]
        },
    )
    timestamp: float = Field(allow_inf_nan=False, description="seconds")
    position: XY
    covariance: list[list[float]] | None = None
    gmm: list[MixtureComponent] | None = Field(None, max_length=16)
    heading: float | None = Field(
        None, allow_inf_nan=False, description="rad, used to start the filter"
    )
    odometry: OdometryIn | None = None
    persistent_fraction: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="share of the error covariance that persists from fix to fix (the filter "
        "carries it beside the state instead of averaging it away); 0: independent fixes",
    )

    _cov = field_validator("covariance")(lambda v: v if v is None else _check_cov(v))

    @model_validator(mode="after")
    def _need_uncertainty(self) -> FixIn:
        if self.covariance is None and not self.gmm:
            raise ValueError("a fix needs a covariance or a gmm")
        if self.gmm and not math.isclose(sum(c.weight for c in self.gmm), 1.0, abs_tol=1e-6):
            raise ValueError("gmm weights must sum to 1")
        return self


class SessionOut(BaseModel):
    id: str
    vehicle_id: str
    filter: str
    options: dict[str, Any]
    created_at: float
    updated_at: float
    revision: int
    n_frames: int
    last_timestamp: float | None
    last: dict[str, Any] | None = None
