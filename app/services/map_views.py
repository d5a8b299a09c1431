"""What the console (and any client) reads about the served map: every traversal's
track, a map image's file and its stored keypoints."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.domain.errors import UnknownTraversal
from app.services.localizer import Localizer
from app.storage.bundle import MapBundle


class UnknownImage(UnknownTraversal):
    """No such image in a traversal (404 like an unknown traversal)."""

    code = "unknown_image"


def tracks(bundle: MapBundle) -> dict[str, Any]:
    """Every traversal's positions, headings and times, in table order (cm / mrad)."""
    m = bundle.manifest
    out = []
    for info in m.traversals:
        t = bundle.table(info.name)
        out.append({
            "name": info.name, "condition": info.condition, "role": info.role,
            "image_id": [str(i) for i in t.image_id],
            "timestamp": np.round(t.timestamp, 3).tolist(),
            "x": np.round(t.x, 2).tolist(), "y": np.round(t.y, 2).tolist(),
            "heading": np.round(t.heading, 3).tolist(),
        })  # fmt: skip
    return {"name": m.name, "geodetic_origin": m.geodetic_origin, "traversals": out}


def _row(bundle: MapBundle, traversal: str, image_id: str) -> int:
    if traversal not in bundle.traversal_names():
        raise UnknownTraversal(f"the map has no traversal {traversal!r}")
    try:
        return bundle.table(traversal).index_of(image_id)
    except KeyError:
        raise UnknownImage(f"traversal {traversal!r} has no image {image_id!r}") from None


def image_file(bundle: MapBundle, traversal: str, image_id: str) -> Path:
    """The stored image file of a map image."""
    return bundle.image_path(traversal, _row(bundle, traversal, image_id))


def keypoints(localizer: Localizer, traversal: str, image_id: str) -> dict[str, Any]:
    """A map image's stored keypoints (working-frame pixels, best first)."""
    _row(localizer.bundle, traversal, image_id)
    f = localizer.stored_features(traversal, image_id)
    size = np.asarray(f.image_size).reshape(-1).tolist()
    return {"traversal": traversal, "image_id": image_id, "image_size": [int(v) for v in size],
            "keypoints": np.round(np.asarray(f.keypoints, np.float64), 1).tolist()}  # fmt: skip
