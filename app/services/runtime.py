"""What a running service holds: the map bundle and everything built from it."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.storage.bundle import MapBundle, open_bundle

log = logging.getLogger("credloc.runtime")


@dataclass
class MapRuntime:
    """The loaded map. Heavy objects are built once, at start-up."""

    bundle: MapBundle
    extras: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, map_dir: Path) -> MapRuntime:
        bundle = open_bundle(map_dir)
        log.info("map %s: %d traversals", bundle.manifest.name, len(bundle.manifest.traversals))
        return cls(bundle=bundle)

    def map_info(self) -> dict[str, Any]:
        m = self.bundle.manifest
        return {
            "name": m.name,
            "format_version": m.format_version,
            "created_at": m.created_at,
            "feature_preset": m.feature_preset,
            "geodetic_origin": m.geodetic_origin,
            "camera": m.camera,
            "traversals": [
                {"name": t.name, "condition": t.condition, "role": t.role, "n_images": t.n_images}
                for t in m.traversals
            ],
            "stages": sorted(m.stages),
        }
