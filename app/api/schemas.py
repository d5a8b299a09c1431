"""Pydantic models of the HTTP interface (the domain never sees them)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    WithJsonSchema,
    field_validator,
    model_validator,
)

CONFIDENCE_DEFAULT = (0.68, 0.95, 0.997)

# Bounds on client numbers. Finite but absurd values (a position of 1e308 m, a speed of
# 1e50 m/s) overflow the filter: without these, such a fix is answered with a 500, or
# accepted and the next good fix of that session fails.
MAX_COORD_M = 1e7  # map-frame positions and mixture means (10 000 km)
MAX_VARIANCE_M2 = MAX_COORD_M**2  # covariance entries (a spread of 10 000 km)
MAX_TIMESTAMP_S = 1e10  # seconds (Unix time until 2286); milliseconds are refused
MAX_SPEED = 1e3  # m/s
MAX_YAW_RATE = 100.0  # rad/s
MAX_ODOMETRY_STD = 1e6  # speed_std (m/s) and yaw_rate_std (rad/s)

Coordinate = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M, allow_inf_nan=False)]


def seconds(t: float) -> float:
    """A timestamp check (pydantic ``AfterValidator``): seconds, not milliseconds."""
    if abs(t) > MAX_TIMESTAMP_S:
        raise ValueError(
            f"timestamp must be in seconds, at most {MAX_TIMESTAMP_S:g} in size; got {t:g} "
            "(milliseconds?)"
        )
    return t


TIMESTAMP_BOUNDS = {"minimum": -MAX_TIMESTAMP_S, "maximum": MAX_TIMESTAMP_S}
Timestamp = Annotated[
    float,
    Field(allow_inf_nan=False, description="seconds", json_schema_extra=TIMESTAMP_BOUNDS),
    AfterValidator(seconds),
]
# checked by _check_cov (its messages say what is wrong); the schema states the shape
Covariance = Annotated[
    list[list[float]],
    WithJsonSchema({
        "type": "array", "minItems": 2, "maxItems": 2,
        "items": {"type": "array", "minItems": 2, "maxItems": 2, "items": {"type": "number"}},
        "description": "2x2, symmetric, positive definite (m^2), entries at most 1e14",
    }),
]  # fmt: skip


def _check_cov(c: list[list[float]]) -> list[list[float]]:
    if len(c) != 2 or any(len(row) != 2 for row in c):
        raise ValueError("covariance must be a finite 2x2 matrix")
    # four numbers: plain floats, not numpy (whose per-call cost is most of a check)
    (a, b), (b_t, d) = c
    if not all(math.isfinite(v) for v in (a, b, b_t, d)):
        raise ValueError("covariance must be a finite 2x2 matrix")
    biggest = max(abs(a), abs(b), abs(b_t), abs(d))
    if biggest > MAX_VARIANCE_M2:
        raise ValueError(f"covariance entries must be at most {MAX_VARIANCE_M2:g} m^2 in size")
    # np.allclose(a, a.T, atol=...) written out for the one off-diagonal pair
    atol = 1e-9 * max(1.0, biggest)
    if abs(b - b_t) > atol + 1e-5 * min(abs(b), abs(b_t)):
        raise ValueError("covariance must be symmetric")
    # LAPACK's eigenvalues, as the filter's factorisations see the matrix
    if np.linalg.eigvalsh(np.array(c, dtype=float)).min() <= 0:
        raise ValueError("covariance must be positive definite")
    return c


class XY(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    x: Coordinate
    y: Coordinate


class MixtureComponent(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    weight: float = Field(gt=0.0, le=1.0, allow_inf_nan=False)
    mean: list[Coordinate] = Field(
        min_length=2, max_length=2, description="error mean (m), map frame"
    )
    covariance: Covariance
    wrong_place: bool = Field(
        False,
        description="the map's wrong-place floor (as /v1/localize marks it): fused, but left "
        "out of the covariance a fix without one gets",
    )

    _cov = field_validator("covariance")(_check_cov)


class OdometryIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    speed: float | None = Field(
        None, ge=-MAX_SPEED, le=MAX_SPEED, allow_inf_nan=False, description="m/s"
    )
    speed_std: float = Field(0.5, gt=0, le=MAX_ODOMETRY_STD, allow_inf_nan=False)
    yaw_rate: float | None = Field(
        None, ge=-MAX_YAW_RATE, le=MAX_YAW_RATE, allow_inf_nan=False, description="rad/s"
    )
    yaw_rate_std: float = Field(0.05, gt=0, le=MAX_ODOMETRY_STD, allow_inf_nan=False)


class SessionOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    preset: Literal["car", "pedestrian"] = "car"
    chi2_level: float | None = Field(None, gt=0.0, lt=1.0, allow_inf_nan=False)
    reject_outliers: bool | None = Field(None, strict=True)  # true or false, not "yes" or 1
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
    on_extrapolated: Literal["widen", "no_fix"] | None = Field(
        None,
        description="a frame's fix flagged extrapolated: fuse it widened (default) or "
        "treat the frame as a no-fix",
    )


class SessionCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [{"vehicle_id": "car-17", "filter": "gsf", "options": {"preset": "car"}}]
        },
    )
    vehicle_id: str = Field(min_length=1, max_length=200)
    filter: Literal["spf", "gsf"] = "spf"
    options: SessionOptions = SessionOptions()

    @model_validator(mode="after")
    def _options_fit_the_filter(self) -> SessionCreate:
        if self.filter == "spf" and self.options.gsf_components is not None:
            raise ValueError("options.gsf_components applies to filter 'gsf' only")
        return self


class FixIn(BaseModel):
    """A fix computed elsewhere: position plus its error covariance and/or mixture."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "timestamp": 12.5,
                    "position": {"x": 103.2, "y": -4.1},
                    "covariance": [[1.2, 0.1], [0.1, 0.4]],
                    "heading": 1.57,
                }
            ],
            # a fix needs a covariance or a mixture (the model validator says so too)
            "anyOf": [
                {"required": ["covariance"], "properties": {"covariance": {"type": "array"}}},
                {"required": ["gmm"], "properties": {"gmm": {"type": "array"}}},
            ],
        },
    )
    timestamp: Timestamp
    position: XY
    covariance: Covariance | None = None
    gmm: list[MixtureComponent] | None = Field(None, min_length=1, max_length=16)
    heading: float | None = Field(
        None, allow_inf_nan=False, description="rad, used to start the filter"
    )
    odometry: OdometryIn | None = None
    persistent_fraction: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        allow_inf_nan=False,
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
        if self.gmm and all(c.wrong_place for c in self.gmm):
            raise ValueError(
                "gmm needs a component with wrong_place false: the wrong-place floor "
                "alone is not a fix's error"
            )
        return self


# -- admin: map changes ------------------------------------------------------------
TRAVERSAL_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"  # = app.pipeline.traversals.TRAVERSAL_NAME


class TraversalAddIn(BaseModel):
    """A traversal to add: a folder under ``CREDLOC_IMPORT_ROOT`` in the ``import csv``
    layout (its images and a ``poses.csv``)."""

    model_config = ConfigDict(extra="forbid")
    src: str = Field(min_length=1, max_length=1024,
                     description="folder relative to CREDLOC_IMPORT_ROOT, e.g. 'drive-0412'")  # fmt: skip
    name: str | None = Field(None, pattern=TRAVERSAL_NAME,
                             description="traversal name (default: the folder's name)")  # fmt: skip
