"""One image in, a location with uncertainty out."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Request, UploadFile
from starlette.concurrency import run_in_threadpool

from app.api.deps import RuntimeDep, SettingsDep
from app.api.query_params import QueryCheckedRoute
from app.api.replies import LocalizeOut, error_responses
from app.api.uploads import (
    IMAGE_RULE,
    locate_checked,
    parse_levels,
    read_image,
    require_multipart,
)
from app.domain.geo import enu_to_geodetic
from app.services.fixes import DEFAULT_LEVELS, inliers_dict, located_to_dict

router = APIRouter(tags=["localize"], route_class=QueryCheckedRoute)

EXAMPLE = {
    "status": "ok", "reason": None, "traversal": "sunny_2", "image_id": "000412",
    "position": {"x": 412.3, "y": -87.1}, "heading": 1.571, "n_kpm": 187,
    "n_kpm_bin": {"index": 3, "n_kpm_range": [150, 240]},
    "uncertainty": {"model": "gaussian", "covariance": [[0.81, 0.05], [0.05, 0.22]],
                    "bounds_m": {"0.68": 0.9, "0.95": 2.1, "0.997": 7.5},
                    "gmm": [{"weight": 0.9, "mean": [0.1, 0.0], "covariance": [[0.5, 0.0], [0.0, 0.2]]}]},
    "error_model_version": "v20261213T012200Z-3fa2c1", "map_version": "m3f9c2a01b7de",
    "support": {"status": "supported", "evidence": {"cue": "per-traversal fixes + inliers", "level": 0.99,
                "votes": [{"condition": "night", "traversal": "night_1", "n_kpm": 64,
                           "offset_m": [0.4, -0.2], "distance_m": 0.45, "mahalanobis2": 0.8,
                           "agrees": True, "right_place_probability": 0.98}],
                "disagreeing": 0, "voting_conditions": 1, "disagree_probability": 0.0,
                "inliers": {"n_kpm": 187, "group": "same_condition", "share_at_or_below": 0.41,
                            "cell_records": 1123, "cell_pairs": 2, "alpha": 0.05,
                            "judged": True, "below": False},
                "widened_by": None, "summary": "0 of 1 ..."}},
    "timings_ms": {"decode": 3.1, "extract": 82.0, "retrieve": 0.4, "read": 0.6, "match": 9.8, "verify": 12.5,
                   "uncertainty": 0.1, "total": 108.4},
}  # fmt: skip


@router.post(
    "/v1/localize",
    response_model=LocalizeOut,
    response_model_exclude_unset=True,
    responses={200: {"content": {"application/json": {"example": EXAMPLE}}},
               **error_responses(400, 413, 415, 422, 503)},
)  # fmt: skip
async def localize(
    request: Request,
    runtime: RuntimeDep,
    settings: SettingsDep,
    image: Annotated[
        UploadFile, File(description=f"the camera image (JPEG, PNG, ...), {IMAGE_RULE}")
    ],
    levels: Annotated[
        str | None, Form(description="confidence levels, e.g. 0.68,0.95,0.997")
    ] = None,
    model: Annotated[Literal["gaussian", "gmm", "both"], Form()] = "both",
    radius: Annotated[
        float | None,
        Form(gt=0, allow_inf_nan=False, description="also report P(error <= radius)"),
    ] = None,
    heading: Annotated[
        float | None,
        Form(allow_inf_nan=False, description="heading hint (rad): ignore map images facing away"),
    ] = None,
    on_extrapolated: Annotated[
        Literal["widen", "no_fix"],
        Form(description="a fix of a kind the map has not seen: widen its regions, or no_fix"),
    ] = "widen",
    matches: Annotated[
        bool, Form(description="also return the winner's inlier matches (inlier_matches)")
    ] = False,
) -> Any:
    """Localize one image: position, matched image, n_kpm and its bin, covariance, bounds, mixture."""
    require_multipart(request.headers.get("content-type"))
    data = await read_image(image, settings.limits.content_types)
    lv = parse_levels(levels, DEFAULT_LEVELS)
    runtime.maybe_follow_current()
    located = await run_in_threadpool(
        locate_checked, runtime.locate, data, lv, radius, heading, on_extrapolated
    )
    request.app.state.metrics.observe_located(located)
    origin = runtime.bundle.manifest.geodetic_origin
    out = shape_reply(located_to_dict(located, model), model, origin)
    if matches:
        out["inlier_matches"] = inliers_dict(located)
    return out


def shape_reply(out: dict[str, Any], model: str, origin: dict[str, float] | None) -> dict[str, Any]:
    """Drop the model the client did not ask for; add WGS84 when the map has an origin."""
    unc = out.get("uncertainty")
    if unc is not None and model == "gaussian":
        unc["gmm"] = unc["gmm_model"] = None
    if unc is not None and model == "gmm":
        unc["gaussian_model"] = None
    out["wgs84"] = None
    if origin is not None and out.get("position") is not None:
        lat, lon = enu_to_geodetic(out["position"]["x"], out["position"]["y"],
                                   (origin["lat"], origin["lon"], origin.get("alt", 0.0)))  # fmt: skip
        out["wgs84"] = {"lat": float(lat), "lon": float(lon)}
    return out
