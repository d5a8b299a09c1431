"""What a running service holds: the map, the localizer and the served error models.

Everything heavy is built once, at start-up. The error models can be swapped while
serving: :meth:`MapRuntime.reload_error_models` loads a version completely before
replacing one reference, so a request sees either the old set or the new one. Other
replicas notice a new ``CURRENT`` through :meth:`maybe_follow_current` (a cheap stat,
at most every few seconds).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.domain.imageio import ImageLimits
from app.services.fixes import FixService
from app.services.localizer import Localizer, LocalizerConfig
from app.services.served_models import ErrorModelSet, load_current
from app.storage.bundle import MapBundle, open_bundle
from app.storage.model_versions import ErrorModelStore

log = logging.getLogger("credloc.runtime")


@dataclass
class MapRuntime:
    bundle: MapBundle
    locate: FixService
    pinned_version: str | None = None
    follow_interval_s: float = 5.0
    _marker: float | None = None
    _checked: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def load(
        cls,
        map_dir: Path,
        localizer_config: LocalizerConfig | None = None,
        limits: ImageLimits | None = None,
        version: str | None = None,
    ) -> MapRuntime:
        bundle = open_bundle(map_dir, require=("features", "index"))
        localizer = Localizer.from_bundle(bundle, config=localizer_config or LocalizerConfig())
        models = load_current(bundle, version)
        if models is None:
            log.warning("map %s has no error models yet: /v1/localize answers 503", bundle.root)
        rt = cls(
            bundle,
            FixService(localizer, models, limits or ImageLimits()),
            pinned_version=version,
        )
        rt._marker = rt.store.current_marker_mtime()
        log.info("map %s: %d traversals, error models %s", bundle.manifest.name,
                 len(localizer.traversals), models.version if models else None)  # fmt: skip
        return rt

    @property
    def store(self) -> ErrorModelStore:
        return ErrorModelStore(self.bundle.error_models_dir)

    @property
    def models(self) -> ErrorModelSet | None:
        return self.locate.models

    def reload_error_models(self, version: str | None = None) -> ErrorModelSet:
        """Load ``version`` (default: CURRENT) fully, then swap it in."""
        with self._lock:
            models = load_current(self.bundle, version)
            if models is None:
                raise FileNotFoundError(f"{self.store.root}: no error-model version to load")
            self.locate = self.locate.with_models(models)
            self._marker = self.store.current_marker_mtime()
            log.info("serving error models %s", models.version)
            return models

    def adopt_rebuild(self, version: str | None) -> bool:
        """Serve a version this replica just rebuilt, unless it is pinned to another.

        Returns whether the version is now served here. A pinned replica
        (``CREDLOC_ERROR_MODEL_VERSION``) keeps its version; CURRENT still names the new
        one for unpinned replicas.
        """
        if self.pinned_version is not None:
            log.info("rebuilt %s; staying on pinned %s", version, self.pinned_version)
            return False
        self.reload_error_models(version)
        return True

    def maybe_follow_current(self) -> None:
        """Pick up a CURRENT changed by another replica's rebuild (throttled stat)."""
        now = time.monotonic()
        if self.pinned_version is not None or now - self._checked < self.follow_interval_s:
            return
        self._checked = now
        marker = self.store.current_marker_mtime()
        if marker is not None and marker != self._marker:
            try:
                self.reload_error_models()
            except Exception:  # keep serving what we have; the next check retries
                log.exception("could not load the new error-model version")

    def close(self) -> None:
        self.locate.localizer.close()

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
            "served_traversals": self.locate.localizer.traversals,
            "error_model_version": self.models.version if self.models else None,
            "stages": sorted(m.stages),
        }
