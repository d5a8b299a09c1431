"""Pydantic models of what the HTTP interface answers (requests are in ``schemas.py``).

Every route declares one of these as its response model, so the OpenAPI schema says
what each reply holds and a reply that drifts from it fails loudly (``extra="forbid"``:
a field added to a reply dict but not here is a 500 in the tests, not a silent drop).
Routes that leave a key out of a reply when it does not apply (``n_kpm_bin`` without a
fix, ``p_within_radius`` without a radius) use ``response_model_exclude_unset``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


# -- errors ---------------------------------------------------------------------------


class ErrorInfo(Out):
    code: str = Field(description="stable machine-readable code, e.g. unknown_session")
    message: str = Field(description="what is wrong, for a person")
    detail: Any = Field(description="structured detail (null when there is nothing to add)")


class ErrorOut(Out):
    """Every error reply: ``{"error": {"code", "message", "detail"}}``."""

    error: ErrorInfo


# -- health and map -------------------------------------------------------------------


class HealthOut(Out):
    status: Literal["ok"]


class ReadyOut(Out):
    status: Literal["ready", "not_ready"]
    map: bool = Field(description="the map is loaded")
    error_models: str | None = Field(description="the error-model version served")
    session_store: Literal["ok", "unavailable"]


class TraversalOut(Out):
    name: str
    condition: str
    role: str = Field(description="database (matched against) or query (held out)")
    n_images: int


class GeodeticOrigin(Out):
    lat: float
    lon: float
    alt: float | None = None


class MapOut(Out):
    name: str
    format_version: int
    created_at: str
    feature_preset: str
    geodetic_origin: GeodeticOrigin | None
    camera: dict[str, float] | None = Field(description="intrinsics (width, height, fx, ...)")
    traversals: list[TraversalOut]
    served_traversals: list[str]
    error_model_version: str | None
    stages: list[str]


# -- localization ---------------------------------------------------------------------


class XYOut(Out):
    x: float
    y: float


class CandidateOut(Out):
    traversal: str
    image_id: str
    index: int
    position: XYOut
    heading: float
    n_kpm: int = Field(description="verified keypoint matches")
    n_putative: int
    retrieval_score: float


class BinOut(Out):
    index: int
    n_kpm_range: list[float | None] = Field(description="[low, high); high null: unbounded")


class LevelOut(Out):
    bound_m: float | None
    equivalent_radius_m: float | None
    status: Literal["ok", "borrowed", "insufficient"]


class ProbabilityWithin(Out):
    radius_m: float
    probability: float | None


class ProvenanceOut(Out):
    traversal: str
    kind: str
    bin: int
    group_requested: str | None
    group_used: str | None
    n_samples: int
    n_effective: float
    shrinkage: float
    error_model_format: int


class ModelOut(Out):
    """One error model's answer for this fix."""

    bin: BinOut
    levels: dict[str, LevelOut] = Field(description="per confidence level")
    provenance: ProvenanceOut
    p_within_radius: ProbabilityWithin | None = None


class ComponentOut(Out):
    weight: float
    mean: list[float] = Field(description="error mean (m), map frame")
    covariance: list[list[float]]
    wrong_place: bool = Field(description="the map's wrong-place floor (see docs)")


class RadiusBoth(Out):
    radius_m: float
    gaussian: float | None
    gmm: float | None


class UncertaintyOut(Out):
    model: Literal["gaussian", "gmm"] = Field(description="which model covariance/bounds_m are")
    covariance: list[list[float]] = Field(description="2x2 error covariance (m^2), map frame")
    bounds_m: dict[str, float | None] = Field(description="error bound per confidence level")
    insufficient_levels: list[str]
    gmm: list[ComponentOut] | None
    gaussian_model: ModelOut | None
    gmm_model: ModelOut | None
    p_within_radius: RadiusBoth | None = None


class ConditionOut(Out):
    estimated: str | None
    probabilities: dict[str, float]


class WGS84(Out):
    lat: float
    lon: float


class LocalizeOut(Out):
    """A localization: the winner's fields (null for ``no_fix``) and its uncertainty."""

    status: Literal["ok", "no_fix"]
    reason: str | None
    traversal: str | None
    image_id: str | None
    index: int | None
    position: XYOut | None = Field(description="map frame (m)")
    heading: float | None = Field(description="rad")
    n_kpm: int | None
    n_putative: int | None
    retrieval_score: float | None
    candidates: list[CandidateOut]
    timings_ms: dict[str, float]
    error_model_version: str | None
    condition: ConditionOut
    n_kpm_bin: BinOut | None = Field(None, description="left out for no_fix")
    uncertainty: UncertaintyOut | None
    wgs84: WGS84 | None = Field(None, description="null without a geodetic origin; not in /frames")


# -- sessions -------------------------------------------------------------------------


class StateMean(Out):
    """The filter state's mean: map-frame position (m), heading (rad), speed (m/s), yaw
    rate (rad/s)."""

    x: float
    y: float
    heading: float
    speed: float
    yaw_rate: float


class StateComponent(Out):
    weight: float
    mean: list[float]
    covariance: list[list[float]]


class PosteriorOut(Out):
    mean: StateMean
    covariance: list[list[float]] = Field(description="5x5 over (x, y, heading, speed, yaw_rate)")
    position_covariance: list[list[float]]
    components: list[StateComponent] | None = Field(description="GSF mixture; null for spf")
    credible_area_m2: dict[str, float]


class UpdateInfo(Out):
    nis: float = Field(description="normalised innovation squared")
    chi2_threshold: float
    passed: bool = Field(description="the NIS passed the gate")
    rejected: bool = Field(description="failed the gate and left out (reject_outliers)")
    failed_in_a_row: int
    innovation: list[float]


class ClientFixOut(Out):
    kind: Literal["client"]
    position: XYOut


class SessionUpdate(Out):
    """An update's outcome (``last`` of a session; a reply adds session_id, revision)."""

    timestamp: float
    posterior: PosteriorOut | None = Field(description="null before the session's first fix")
    update: UpdateInfo | None = Field(description="null when the filter (re)started")
    restarted: bool
    fix: ClientFixOut | LocalizeOut | None = Field(
        description="the client's fix (/fixes) or the frame's localization (/frames)"
    )
    heading_known: bool = True


class UpdateOut(SessionUpdate):
    session_id: str
    revision: int = Field(description="the session revision this update made")


class SessionOut(Out):
    id: str
    vehicle_id: str
    filter: Literal["spf", "gsf"]
    options: dict[str, Any] = Field(description="creation options and the filter's config")
    created_at: float
    updated_at: float
    revision: int
    n_frames: int
    last_timestamp: float | None
    last: SessionUpdate | None = None


class HistoryPosterior(Out):
    mean: StateMean
    covariance: list[list[float]] = Field(description="5x5 over (x, y, heading, speed, yaw_rate)")


class HistoryEntry(Out):
    """One committed update of a session."""

    revision: int = Field(description="the session revision this update made")
    committed_at: float = Field(description="server time of the commit (Unix s)")
    idempotency_key: str | None = Field(description="the client's key, if it sent one")
    kind: Literal["fix", "frame"] = Field(description="/fixes, or an image (/frames, stream)")
    timestamp: float = Field(description="the update's own time (s)")
    status: Literal[
        "started", "restarted", "fused", "fused_failing_gate", "rejected", "predicted", "waiting"
    ] = Field(
        description="started: the filter (re)started from this fix; restarted: a restart "
        "after a run of gate failures; fused / fused_failing_gate: the fix was fused and "
        "passed / failed the NIS gate; rejected: it failed the gate and was left out; "
        "predicted: a frame without a fix moved the belief to its time; waiting: a frame "
        "without a fix before the first fix"
    )
    accepted: bool = Field(description="the fix went into the belief")
    nis: float | None = Field(description="normalised innovation squared (null: no update)")
    fix_position: XYOut | None = Field(description="the fix (null: a frame without one)")
    posterior: HistoryPosterior | None


class HistoryOut(Out):
    session_id: str
    revision: int = Field(description="the session's current revision")
    capacity: int = Field(description="entries kept per session (CREDLOC_SESSIONS__HISTORY_LENGTH)")
    entries: list[HistoryEntry] = Field(description="in revision order, oldest first")
    more: bool = Field(description="entries after the last one returned were left out (limit)")


# -- admin ----------------------------------------------------------------------------


class RebuildStarted(Out):
    job_id: str
    state: Literal["queued", "running", "succeeded", "failed"]
    status_url: str


class JobOut(Out):
    id: str
    kind: str
    state: Literal["queued", "running", "succeeded", "failed"]
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: dict[str, Any] | None = Field(description="the last progress event")
    result: dict[str, Any] | None = Field(description='on success: {"version", ...}')
    error: str | None
    log_tail: list[str]


class VersionOut(Out):
    version: str
    created_at: str | None
    traversals: list[str] | None
    n_records: int | None
    build_seconds: float | None
    calibration: dict[str, Any] | None = Field(description="the leave-one-out self-check")
    reliability_diagram: str | None = Field(description="URL of the PNG, null without one")


class VersionsOut(Out):
    current: str | None = Field(description="the version named in CURRENT")
    served: str | None = Field(description="the version this replica serves")
    versions: list[VersionOut] = Field(description="newest first")
