"""The served map's data for drawing it: traversal tracks, map images and keypoints."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from app.api.deps import RuntimeDep
from app.api.query_params import QueryCheckedRoute
from app.api.replies import KeypointsOut, MapTracksOut, error_responses
from app.services import map_views

router = APIRouter(prefix="/v1/map", tags=["map"], route_class=QueryCheckedRoute)
IMAGE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png"}


@router.get("/tracks", response_model=MapTracksOut, responses=error_responses(503))
async def map_tracks(runtime: RuntimeDep) -> Any:
    """Every traversal's positions (m, map frame), headings and times, in table order."""
    return await run_in_threadpool(map_views.tracks, runtime.bundle)


@router.get(
    "/traversals/{traversal}/images/{image_id}",
    response_class=FileResponse,
    responses={200: {"content": {t: {} for t in sorted(set(IMAGE_TYPES.values()))},
                     "description": "the stored image file"}, **error_responses(404, 503)},
)  # fmt: skip
async def map_image(traversal: str, image_id: str, runtime: RuntimeDep) -> FileResponse:
    """A map image as stored (404 unknown_traversal / unknown_image)."""
    path = map_views.image_file(runtime.bundle, traversal, image_id)
    media = IMAGE_TYPES.get(path.suffix.lower(), "application/octet-stream")
    return FileResponse(path, media_type=media, headers={"Cache-Control": "max-age=3600"})


@router.get(
    "/traversals/{traversal}/images/{image_id}/keypoints",
    response_model=KeypointsOut,
    responses=error_responses(404, 503),
)
async def map_keypoints(traversal: str, image_id: str, runtime: RuntimeDep) -> Any:
    """A map image's stored keypoints (pixels in its working frame, best first)."""
    localizer = runtime.locate.localizer
    return await run_in_threadpool(map_views.keypoints, localizer, traversal, image_id)
