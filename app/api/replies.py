"""Pydantic models of what the HTTP interface answers (requests are in ``schemas.py``).

Every route declares one of these as its response model, so the OpenAPI schema says
what each reply holds (``tests/api/test_openapi.py`` rejects a route answering an
untyped object, and schema fuzzing checks the answers against it). Most models are
closed (``extra="forbid"``): a field added to a reply dict but not here is a 500 in the
tests, not a silent drop. The localize reply allows extra keys at its top level and in
``uncertainty``: fields added there by other routes' code are passed through. Routes
that leave a key out when it does not apply (``n_kpm_bin`` without a fix) use
``response_model_exclude_unset``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Closed(BaseModel):
    model_config = ConfigDict(extra="forbid")


class XYOut(Closed):
    x: float
    y: float


class LatLon(Closed):
    lat: float
    lon: float


class BinOut(Closed):
    index: int
    n_kpm_range: list[float | None] = Field(description="[lo, hi); hi is null for the last bin")


class CandidateOut(Closed):
    traversal: str
    image_id: str
    index: int
    position: XYOut
    heading: float
    n_kpm: int
    n_putative: int
    retrieval_score: float


class ConditionOut(Closed):
    estimated: str | None
    probabilities: dict[str, float]


class LevelOut(Closed):
    bound_m: float | None
    equivalent_radius_m: float | None
    status: str


class ProbabilityWithin(Closed):
    radius_m: float
    probability: float | None


class ModelDetail(Closed):
    bin: BinOut
    levels: dict[str, LevelOut]
    provenance: dict[str, Any]
    p_within_radius: ProbabilityWithin | None = None
    hdr_log_thresholds: dict[str, float | None] | None = Field(
        None,
        description="GMM only: per level c, the natural-log density t_c of the error mixture "
        "`uncertainty.gmm` (1/m^2, all components) whose region {delta : log p(delta) >= t_c} "
        "is the calibrated c highest-density region of the error delta = fix - truth; null "
        "for an insufficient level (unbounded region)",
    )


class ComponentOut(Closed):
    weight: float
    mean: list[float] = Field(description="error mean (m), map frame")
    covariance: list[list[float]]
    wrong_place: bool


class PWithinBoth(Closed):
    radius_m: float
    gaussian: float | None
    gmm: float | None


class UncertaintyOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    model: Literal["gaussian", "gmm"]
    covariance: list[list[float]] = Field(description="error covariance (m^2), map frame")
    bounds_m: dict[str, float | None] = Field(
        description="per level c, the radius with P(|error| <= radius) >= c (discs on the "
        "error's length)"
    )
    insufficient_levels: list[str]
    gmm: list[ComponentOut] | None
    gaussian_model: ModelDetail | None
    gmm_model: ModelDetail | None
    p_within_radius: PWithinBoth | None = None


class InlierMatchesOut(Closed):
    query_size: list[int] = Field(description="(width, height) of the query's working frame")
    map_size: list[int] = Field(description="(width, height) of the map image's working frame")
    query_xy: list[list[float]] = Field(description="(k, 2) pixels in the query's working frame")
    map_xy: list[list[float]] = Field(description="(k, 2) pixels in the map image's frame")


class SupportVoteOut(Closed):
    condition: str
    traversal: str = Field(description="that condition's traversal with the most inliers")
    n_kpm: int
    offset_m: list[float] = Field(description="its fix minus the winner's (m, map frame)")
    distance_m: float
    mahalanobis2: float = Field(description="offset against both models' covariances")
    agrees: bool = Field(description="mahalanobis2 within the chi-square quantile of level")
    right_place_probability: float = Field(
        description="chance that this fix is at the right place, from its n_kpm bin's "
        "wrong-place rate and its offset (a lane or misalignment away vs a wrong place); "
        "the vote counts by it"
    )


class InlierEvidenceOut(Closed):
    n_kpm: int = Field(description="the winner's verified inliers")
    group: str = Field(description="the winner's model cell it is judged in")
    share_at_or_below: float = Field(
        description="share of that cell's own fitting records with at most n_kpm inliers"
    )
    cell_records: int
    cell_pairs: int = Field(description="traversal pairs those records come from")
    alpha: float = Field(description="flagged when share_at_or_below < alpha")
    judged: bool = Field(description="false: the cell has too few own records to judge by")
    below: bool


class SupportEvidenceOut(Closed):
    cue: Literal["per-traversal fixes + inliers"]
    level: float = Field(description="the region the votes are judged against")
    votes: list[SupportVoteOut] = Field(description="one per other condition that verified")
    disagreeing: int
    voting_conditions: int
    disagree_probability: float = Field(
        description="chance that most right-place votes disagree; the votes flag the fix above 0.5"
    )
    inliers: InlierEvidenceOut | None = Field(
        description="the winner's inliers against its cell's records (null: a model file "
        "from before the cue)"
    )
    widened_by: Literal["votes", "pair_offsets", "votes+pair_offsets"] | None = Field(
        description="what an extrapolated fix's regions are widened by (null: supported)"
    )
    summary: str


class SupportOut(Closed):
    """Whether the map holds training evidence of this fix's kind (docs/service.md)."""

    status: Literal["supported", "extrapolated"] = Field(
        description="extrapolated: more likely than not, most other conditions' right-place "
        "best fixes contradict the winner "
        "(its regions widened by their offsets), or it has fewer inliers than all but alpha "
        "of its model cell's records (widened by the map's between-pair offsets)"
    )
    evidence: SupportEvidenceOut


class LocalizeOut(BaseModel):
    """The /v1/localize reply (see docs/service.md)."""

    model_config = ConfigDict(extra="allow")
    status: Literal["ok", "no_fix"]
    reason: str | None
    traversal: str | None
    image_id: str | None
    index: int | None
    position: XYOut | None
    heading: float | None
    n_kpm: int | None
    n_putative: int | None
    retrieval_score: float | None
    candidates: list[CandidateOut]
    timings_ms: dict[str, float]
    error_model_version: str | None
    map_version: str | None = Field(
        None, description="the map version (traversals) this reply was computed on"
    )
    condition: ConditionOut
    n_kpm_bin: BinOut | None = Field(None, description="left out for a no-fix")
    uncertainty: UncertaintyOut | None
    wgs84: LatLon | None = Field(None, description="null without a geodetic origin; not in /frames")
    inlier_matches: InlierMatchesOut | None = Field(
        None, description="the winner's verified matches (only when the request set matches)"
    )
    support: SupportOut | None = Field(
        None, description="whether the map holds evidence of this fix's kind (null: no fix)"
    )


# -- map data ------------------------------------------------------------------------
class TrackOut(Closed):
    name: str
    condition: str
    role: str
    image_id: list[str]
    timestamp: list[float] = Field(description="seconds")
    x: list[float] = Field(description="m, map frame")
    y: list[float] = Field(description="m, map frame")
    heading: list[float] = Field(description="rad, map frame")


class MapTracksOut(Closed):
    name: str
    geodetic_origin: dict[str, float] | None = Field(
        description="lat, lon, alt of the map frame's origin (x east, y north), or null"
    )
    traversals: list[TrackOut]


class KeypointsOut(Closed):
    traversal: str
    image_id: str
    image_size: list[int] = Field(description="(width, height) of the working frame")
    keypoints: list[list[float]] = Field(description="(n, 2) pixels in the working frame")


# -- error models --------------------------------------------------------------------
class ModelCalibration(Closed):
    ece: float | None
    ece_tie_aware: float | None = None
    coverage: dict[str, float | None]


class TraversalCalibration(Closed):
    condition: str | None
    n: int
    gaussian: ModelCalibration | None = None
    gmm: ModelCalibration | None = None


class CalibrationWarning(Closed):
    traversal: str
    condition: str | None
    model: str
    level: float
    observed: float
    band: list[float]
    verdict: str
    message: str


class CalibrationOut(Closed):
    method: str | None
    per_traversal: dict[str, TraversalCalibration]
    warnings: list[CalibrationWarning]


class VersionSummary(Closed):
    version: str
    created_at: str | None
    traversals: list[str]
    n_records: int | None
    build_seconds: float | None
    calibration: CalibrationOut | None = Field(
        description="the leave-one-traversal-out self-check, or null when it did not run"
    )


class ErrorModelsOut(Closed):
    current: str | None = Field(description="the version CURRENT names")
    served: str | None = Field(description="the version this replica serves")
    versions: list[VersionSummary] = Field(description="newest first")


class ReliabilityCurve(Closed):
    levels: list[float] = Field(description="nominal confidence levels")
    observed: list[float | None] = Field(description="held-out share inside each region")
    ece: float | None
    ece_ci: list[float | None] | None = None


class TraversalReliability(Closed):
    condition: str | None
    n: int
    gaussian: ReliabilityCurve | None = None
    gmm: ReliabilityCurve | None = None


class BoundsBin(Closed):
    index: int
    n_kpm_range: list[float | None]
    n_samples: int = Field(description="the traversal's own records in the bin")
    n_effective: float = Field(description="after borrowing from other traversals")
    bounds_m: dict[str, float | None] = Field(description="sigma_c per level (null: unbounded)")


class TraversalBounds(Closed):
    condition: str | None
    n_records: int | None
    bins: list[BoundsBin]


class VersionDetailOut(Closed):
    version: str
    summary: VersionSummary
    served: bool
    reliability: dict[str, TraversalReliability] = Field(
        description="per held-out traversal, the reliability curves (empty without self-check)"
    )
    bounds: dict[str, TraversalBounds] = Field(
        description="per traversal, the pooled Gaussian model's sigma_c bounds by n_kpm bin"
    )


# -- metrics summary -----------------------------------------------------------------
class RouteStats(Closed):
    route: str
    method: str
    status: str
    count: float


class LatencyStats(Closed):
    name: str = Field(description="route template or stage name")
    count: float
    sum_seconds: float
    p50_seconds: float | None = Field(description="from the histogram's buckets")
    p95_seconds: float | None


class MetricsSummaryOut(Closed):
    uptime_seconds: float
    requests: list[RouteStats]
    request_latency: list[LatencyStats]
    stage_latency: list[LatencyStats]
    localizations: dict[str, float]
    live_sessions: float | None
    ws_overflow: float


# -- errors --------------------------------------------------------------------------
class ErrorDetail(BaseModel):
    code: str
    message: str
    detail: Any = None


class ErrorOut(BaseModel):
    """Every error: ``{"error": {"code", "message", "detail"}}`` (api/errors.py)."""

    error: ErrorDetail


ERROR_STATUSES = {
    400: "the body cannot be parsed (malformed multipart or JSON)",
    401: "no bearer token",
    403: "wrong token, or the admin API is disabled",
    404: "no such session, job, version or diagram",
    409: "conflict: a stale timestamp, a rebuild already running, a newer record format",
    413: "the body is over the upload limit",
    415: "the body or the image part has a content type not accepted",
    422: "invalid input: parameters, body fields, image, idempotency key",
    429: "rate limited: wait for Retry-After seconds",
    503: "not ready: map or error models not loaded, or the session store unavailable",
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for a route: each status with the error body's model."""
    return {s: {"model": ErrorOut, "description": ERROR_STATUSES.get(s, "error")} for s in statuses}


IN_PROGRESS_409 = {
    "model": ErrorOut,
    "description": "conflict: a timestamp older than the session's last, or (code "
    "idempotency_key_in_progress) a re-send whose first request with this Idempotency-Key "
    "is still being processed: re-send it after Retry-After seconds to get its answer",
    "headers": {
        "Retry-After": {
            "description": "seconds (with idempotency_key_in_progress)",
            "schema": {"type": "integer", "minimum": 1},
        }
    },
}


# -- admin jobs and map versions ----------------------------------------------------
class JobAccepted(Closed):
    job_id: str
    kind: str
    state: str
    status_url: str


class JobProgress(BaseModel):
    model_config = ConfigDict(extra="allow")
    stage: str | None = Field(None, description="e.g. cross-validation")
    done: int | None = Field(None, description="tasks finished (cached ones included)")
    total: int | None = None
    item: str | None = Field(None, description="the task that just finished")


class JobOut(BaseModel):
    """A background job (any replica's), as kept in the shared job store. Extra keys are
    allowed: a field added to a job must not turn its route into a 500."""

    model_config = ConfigDict(extra="allow")
    id: str
    kind: Literal["error-models", "add-traversal", "retire-traversal"]
    params: dict[str, Any] = Field(description="add-traversal: src, name; retire-traversal: name")
    state: Literal["queued", "running", "succeeded", "failed"]
    replica: str = Field(description="host:pid of the replica running it")
    created_at: float
    started_at: float | None
    finished_at: float | None
    heartbeat_at: float | None = Field(description="last lease renewal (every 2 s while running)")
    progress: JobProgress = Field(
        description="the child's last progress line: stage, done, total, item"
    )
    result: dict[str, Any] | None = Field(
        description="on success: version, map_version, served_here, warnings (and for a "
        "traversal change its vocabulary_fit and seconds per stage)"
    )
    error: str | None
    log_tail: list[str]
    pid: int | None = Field(None, description="the job's child process on its replica")


class JobList(Closed):
    jobs: list[JobOut] = Field(description="newest first, every replica's")


class MapVersionOut(Closed):
    version: str = Field(description="m + 12 hex digits of the content: same map, same name")
    traversals: list[str]
    created_at: str
    parent: str | None
    change: dict[str, Any] = Field(description="{kind: build|add|retire|legacy, traversal?}")
    error_model_versions: list[str] = Field(description="error-model versions fitted on it")


class MapVersionList(Closed):
    current: str | None = Field(description="the map version CURRENT's error models name")
    served: str | None = Field(description="the map version this replica serves")
    versions: list[MapVersionOut] = Field(description="newest first")


# -- health and map ------------------------------------------------------------------
class HealthOut(Closed):
    status: Literal["ok"]


class ReadyOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    status: Literal["ready", "not_ready"]
    map: bool
    map_version: str | None = Field(
        None, description="the map version served (its traversals); the error models name it"
    )
    error_models: str | None = Field(description="the error-model version served")
    session_store: Literal["ok", "unavailable"]


class TraversalInfoOut(Closed):
    name: str
    condition: str
    role: str
    n_images: int


class MapInfoOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    format_version: int
    created_at: str | None
    feature_preset: str | None
    geodetic_origin: dict[str, float] | None
    camera: dict[str, Any] | None
    traversals: list[TraversalInfoOut]
    served_traversals: list[str]
    map_version: str | None = Field(None, description="the map version served")
    error_model_version: str | None
    stages: list[str]


# -- sessions ----------------------------------------------------------------------
class StateMean(Closed):
    """The filter state's mean: map-frame position (m), heading (rad), speed (m/s), yaw
    rate (rad/s)."""

    x: float
    y: float
    heading: float
    speed: float
    yaw_rate: float


class StateComponent(Closed):
    weight: float
    mean: list[float]
    covariance: list[list[float]]


class PosteriorOut(Closed):
    mean: StateMean
    covariance: list[list[float]] = Field(description="5x5 over (x, y, heading, speed, yaw_rate)")
    position_covariance: list[list[float]]
    components: list[StateComponent] | None = Field(description="GSF mixture; null for spf")
    credible_area_m2: dict[str, float]


class UpdateInfo(Closed):
    nis: float = Field(description="normalised innovation squared")
    chi2_threshold: float
    passed: bool = Field(description="the NIS passed the gate")
    rejected: bool = Field(description="failed the gate and left out (reject_outliers)")
    failed_in_a_row: int
    innovation: list[float]


class ClientFixOut(Closed):
    kind: Literal["client"]
    position: XYOut


class SessionUpdate(Closed):
    """An update's outcome (``last`` of a session; a reply adds session_id, revision)."""

    timestamp: float
    posterior: PosteriorOut | None = Field(description="null before the session's first fix")
    update: UpdateInfo | None = Field(description="null when the filter (re)started")
    restarted: bool
    fix: ClientFixOut | LocalizeOut | None = Field(
        description="the client's fix (/fixes) or the frame's localization (/frames)"
    )
    heading_known: bool = True
    support: SupportOut | None = Field(
        None, description="the fused fix's support flag (null: a client's fix or no fix)"
    )


class UpdateOut(SessionUpdate):
    session_id: str
    revision: int = Field(description="the session revision this update made")


class SessionOut(Closed):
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


class HistoryPosterior(Closed):
    mean: StateMean
    covariance: list[list[float]] = Field(description="5x5 over (x, y, heading, speed, yaw_rate)")


class HistoryEntry(Closed):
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


class HistoryOut(Closed):
    session_id: str
    revision: int = Field(description="the session's current revision")
    capacity: int = Field(description="entries kept per session (CREDLOC_SESSIONS__HISTORY_LENGTH)")
    entries: list[HistoryEntry] = Field(description="in revision order, oldest first")
    more: bool = Field(description="entries after the last one returned were left out (limit)")


# -- sessions: list and live feed ----------------------------------------------------
class SessionSummary(Closed):
    id: str
    vehicle_id: str
    filter: str
    created_at: float
    updated_at: float
    revision: int
    n_frames: int
    last_timestamp: float | None


class SessionsOut(Closed):
    sessions: list[SessionSummary] = Field(description="most recently updated first")
    truncated: bool = Field(description="more sessions exist than the limit returned")


class SessionEvent(HistoryEntry):
    """One committed update as the live feed sends it: the history entry, its session
    and the NIS gate it was judged against."""

    session_id: str
    chi2_threshold: float | None = Field(
        description="the chi-square gate on NIS for this update (null: no update)"
    )


# -- admin error-model versions ---------------------------------------------------
class VersionOut(Closed):
    version: str
    map_version: str | None = Field(description="the map version the models were fitted on")
    created_at: str | None
    traversals: list[str] | None
    n_records: int | None
    build_seconds: float | None
    calibration: dict[str, Any] | None = Field(description="the leave-one-out self-check")
    reliability_diagram: str | None = Field(description="URL of the PNG, null without one")


class VersionsOut(Closed):
    current: str | None = Field(description="the version named in CURRENT")
    served: str | None = Field(description="the version this replica serves")
    served_map_version: str | None = Field(description="the map version this replica serves")
    versions: list[VersionOut] = Field(description="newest first")
