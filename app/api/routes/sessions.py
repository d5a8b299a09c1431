"""Per-vehicle filter sessions over REST."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, File, Form, Query, Request, Response, UploadFile, status
from pydantic import AfterValidator
from starlette.concurrency import run_in_threadpool

from app.api.deps import RuntimeDep, SessionsDep, SettingsDep
from app.api.idempotency import (
    REPLAYED_HEADER,
    IdempotencyKeyHeader,
    fix_idempotency,
    frame_idempotency,
)
from app.api.query_params import QueryCheckedRoute
from app.api.replies import IN_PROGRESS_409, HistoryOut, SessionOut, UpdateOut, error_responses
from app.api.schemas import (
    MAX_ODOMETRY_STD,
    MAX_SPEED,
    MAX_YAW_RATE,
    TIMESTAMP_BOUNDS,
    FixIn,
    OdometryIn,
    SessionCreate,
    seconds,
)
from app.api.uploads import IMAGE_RULE, locate_checked, read_image, require_multipart
from app.domain.filters import Odometry
from app.domain.types import Gaussian, GaussianMixture, Measurement
from app.services.fixes import DEFAULT_LEVELS
from app.services.sessions import SessionService
from app.storage.sessions import Committed, Idempotency, SessionRecord

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], route_class=QueryCheckedRoute)


def session_out(record: SessionRecord) -> dict[str, Any]:
    return {
        "id": record.id, "vehicle_id": record.vehicle_id, "filter": record.filter,
        "options": record.options, "created_at": record.created_at,
        "updated_at": record.updated_at, "revision": record.revision,
        "n_frames": record.n_frames, "last_timestamp": record.last_timestamp, "last": record.last,
    }  # fmt: skip


def odometry_of(odo: OdometryIn | None, timestamp: float) -> Odometry | None:
    if odo is None or (odo.speed is None and odo.yaw_rate is None):
        return None
    return Odometry(timestamp, odo.speed, odo.speed_std, odo.yaw_rate, odo.yaw_rate_std)


def measurement_of(fix: FixIn) -> Measurement:
    """A client fix -> Measurement (a mixture alone also gives its moment-matched Gaussian)."""
    mixture = None
    if fix.gmm:
        mixture = GaussianMixture(
            np.array([c.weight for c in fix.gmm]),
            np.array([c.mean for c in fix.gmm]),
            np.array([c.covariance for c in fix.gmm]),
        )
    if fix.covariance is not None:
        error = Gaussian(np.zeros(2), np.asarray(fix.covariance))
    else:
        assert fix.gmm is not None and mixture is not None
        # without a marked wrong-place floor (FixIn keeps at least one component), which
        # would make every such fix +-100s of m
        keep = np.array([not c.wrong_place for c in fix.gmm])
        w = mixture.weights[keep]
        error = GaussianMixture(
            w / w.sum(), mixture.means[keep], mixture.covs[keep]
        ).moment_matched()
    return Measurement(
        fix.timestamp,
        np.array([fix.position.x, fix.position.y]),
        error,
        mixture,
        source={"kind": "client"},
        persistent_fraction=fix.persistent_fraction,
    )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=SessionOut,
    response_model_exclude_unset=True,
    responses=error_responses(503),
)
async def create_session(body: SessionCreate, sessions: SessionsDep) -> Any:
    """Open a filter session for one vehicle."""
    opts = body.options.model_dump(exclude_none=True)
    return session_out(await run_in_threadpool(sessions.create, body.vehicle_id, body.filter, opts))


@router.get(
    "/{session_id}",
    response_model=SessionOut,
    response_model_exclude_unset=True,
    responses=error_responses(404, 409, 503),
)
async def get_session(session_id: str, sessions: SessionsDep) -> Any:
    """A session's configuration and its latest posterior."""
    return session_out(await run_in_threadpool(sessions.get, session_id))


@router.delete(
    "/{session_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    responses=error_responses(404, 503),
)
async def delete_session(session_id: str, sessions: SessionsDep) -> Response:
    """Close a session."""
    await run_in_threadpool(sessions.delete, session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/history", response_model=HistoryOut, responses=error_responses(404, 409, 503)
)
async def get_history(
    session_id: str,
    sessions: SessionsDep,
    after_revision: Annotated[int, Query(ge=0, description="entries after this revision")] = 0,
    limit: Annotated[int | None, Query(ge=1, le=100_000, description="at most this many")] = None,
) -> HistoryOut:
    """The session's committed updates, oldest first (the last CREDLOC_SESSIONS__HISTORY_LENGTH)."""
    h = await run_in_threadpool(sessions.history, session_id, after_revision, limit)
    return HistoryOut.model_validate(h, from_attributes=True)


def reply_of(done: Committed, request: Request, response: Response | None) -> dict[str, Any]:
    """An update's answer; a replay says so in a header (WebSocket: ``replayed``)."""
    if done.replayed:
        request.app.state.metrics.idempotent_replays.inc()
        if response is not None:
            response.headers[REPLAYED_HEADER] = "true"
    return {"session_id": done.session_id, "revision": done.revision, **done.reply}


@router.post(
    "/{session_id}/fixes",
    response_model=UpdateOut,
    response_model_exclude_unset=True,
    responses=error_responses(404, 409, 503),
)
async def post_fix(
    session_id: str,
    fix: FixIn,
    request: Request,
    response: Response,
    idempotency_key: IdempotencyKeyHeader = None,
) -> Any:
    """Fuse a fix computed elsewhere (position + covariance and/or mixture)."""
    # the busiest route: the service read here, not through SessionsDep (each dependency
    # is a sub-solve of FastAPI's per request)
    sessions: SessionService = request.app.state.sessions
    m = measurement_of(fix)
    odo = odometry_of(fix.odometry, fix.timestamp)
    fix_info = {"kind": "client", "position": {"x": fix.position.x, "y": fix.position.y}}
    idem = fix_idempotency(idempotency_key, fix)
    t0 = time.perf_counter()
    done = await run_in_threadpool(
        sessions.apply_fix, session_id, m, fix.heading, odo, fix_info, idem
    )
    request.app.state.metrics.observe_stages({"filter": (time.perf_counter() - t0) * 1000.0})
    return reply_of(done, request, response)


def frame_measurement(
    located: Any, record_filter: str, model: str | None, timestamp: float
) -> Measurement | None:
    """The session's measurement from a located frame, with the error model it asked for."""
    kind = model or ("gmm" if record_filter == "gsf" else "gaussian")
    m = located.measurement(timestamp, kind)
    if m is None:
        return None
    if kind == "gaussian":
        return replace(m, error_mixture=None)
    if m.error_mixture is None:
        return m
    if record_filter == "gsf":
        return m
    # an SPF takes the mixture's moments, without the wrong-place floor (+-100s of m)
    core = located.gmm.core_mixture() if located.gmm is not None else m.error_mixture
    return replace(m, error=core.moment_matched())


def process_frame(
    sessions: Any,
    runtime: Any,
    session_id: str,
    data: bytes,
    timestamp: float,
    odo: Odometry | None,
    idem: Idempotency | None = None,
) -> tuple[Committed, Any]:
    """Localize a frame and fuse it into the session (runs in a worker thread); the
    update and the localization (None: a replay, answered without localizing).

    With a key, the key is claimed first: a re-send while this one is localizing is
    409 ``idempotency_key_in_progress`` (on any replica), not a second localization."""
    claim = None
    if idem is not None:
        seen = sessions.begin(session_id, idem)
        if isinstance(seen, Committed):
            return seen, None
        claim = seen
    try:
        return _localize_and_apply(sessions, runtime, session_id, data, timestamp, odo, idem)
    finally:
        if claim is not None:
            sessions.release(claim)


def _localize_and_apply(
    sessions: Any,
    runtime: Any,
    session_id: str,
    data: bytes,
    timestamp: float,
    odo: Odometry | None,
    idem: Idempotency | None,
) -> tuple[Committed, Any]:
    from app.services.fixes import located_to_dict

    record = sessions.get(session_id)
    on_extrapolated = record.options.get("on_extrapolated") or "widen"
    located = locate_checked(runtime.locate, data, DEFAULT_LEVELS, None, None, on_extrapolated)
    fix = located_to_dict(located)
    m = frame_measurement(located, record.filter, record.options.get("model"), timestamp)
    heading = located.result.winner.pose.heading if located.result.winner else None
    t0 = time.perf_counter()
    if m is None:
        done = sessions.apply_no_fix(session_id, timestamp, odo, fix, idem)
    else:
        done = sessions.apply_fix(session_id, m, heading, odo, fix, idem, "frame")
    # the filter stage (load, update, store) joins the frame's localization timings
    located.timings_ms["filter"] = round((time.perf_counter() - t0) * 1000.0, 3)
    return done, located


@router.post(
    "/{session_id}/frames",
    response_model=UpdateOut,
    response_model_exclude_unset=True,
    responses={**error_responses(404, 503), 409: IN_PROGRESS_409},
)
async def post_frame(
    session_id: str,
    request: Request,
    response: Response,
    sessions: SessionsDep,
    runtime: RuntimeDep,
    settings: SettingsDep,
    image: Annotated[UploadFile, File(description=f"the camera frame, {IMAGE_RULE}")],
    timestamp: Annotated[
        float,
        Form(
            allow_inf_nan=False, description="capture time (s)", json_schema_extra=TIMESTAMP_BOUNDS
        ),
        AfterValidator(seconds),
    ],
    speed: Annotated[float | None, Form(ge=-MAX_SPEED, le=MAX_SPEED, allow_inf_nan=False)] = None,
    speed_std: Annotated[float, Form(gt=0, le=MAX_ODOMETRY_STD, allow_inf_nan=False)] = 0.5,
    yaw_rate: Annotated[
        float | None, Form(ge=-MAX_YAW_RATE, le=MAX_YAW_RATE, allow_inf_nan=False)
    ] = None,
    yaw_rate_std: Annotated[float, Form(gt=0, le=MAX_ODOMETRY_STD, allow_inf_nan=False)] = 0.05,
    idempotency_key: IdempotencyKeyHeader = None,
) -> Any:
    """Localize a frame and fuse it into the session's filter; returns fix and posterior."""
    require_multipart(request.headers.get("content-type"))
    data = await read_image(image, settings.limits.content_types)
    odometry = OdometryIn(
        speed=speed, speed_std=speed_std, yaw_rate=yaw_rate, yaw_rate_std=yaw_rate_std
    )
    idem = frame_idempotency(idempotency_key, timestamp, odometry, data)
    runtime.maybe_follow_current()
    done, located = await run_in_threadpool(
        process_frame, sessions, runtime, session_id, data, timestamp,
        odometry_of(odometry, timestamp), idem,
    )  # fmt: skip
    if located is not None:
        request.app.state.metrics.observe_located(located)
    return reply_of(done, request, response)
