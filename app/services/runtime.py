"""What a running service holds: the served version of the map and its error models.

A served version is one :class:`FixService`: the localizer of one **map version**
(its traversals, indexes and features) with the error-model version fitted on it.
The error models' ``CURRENT`` names both (every error-model version records its map
version, ``app/storage/map_versions.py``), and a replica swaps them together: it loads
the new version completely, then replaces one reference, so a request that started
on the old version finishes on it and no request ever pairs new models with an old
map. Other replicas notice a new ``CURRENT`` through :meth:`maybe_follow_current` (a
cheap stat, at most every few seconds); a new map version is loaded in a background
thread while the old one keeps serving.
"""

from __future__ import annotations

import gc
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
from app.storage.map_versions import MapVersion, legacy_map_version, load_map_version
from app.storage.model_versions import ErrorModelStore

log = logging.getLogger("credloc.runtime")


def settle_heap() -> None:
    """Put what is alive now (the served map and models: ~330k tracked objects on the
    demo map) out of the cyclic garbage collector's way (``gc.freeze``).

    A full collection traversed them all: a pause of 140-220 ms of every request in
    flight, every few thousand session updates, which was the tail of the fix latency
    (p99 ~60 ms from one client whose p50 is 2.5 ms). Frozen objects are still freed
    when their last reference goes; only cyclic garbage among them would stay, so a
    version swap unfreezes and collects first (the version given up is collected,
    one such pause per swap) before freezing the new one."""
    gc.unfreeze()
    gc.collect()
    gc.freeze()


def map_version_of(bundle: MapBundle, models: ErrorModelSet | None) -> MapVersion:
    """The map version ``models`` were fitted on (the bundle's database traversals for
    versions from before map versions, or when there are no models yet)."""
    if models is None:
        return legacy_map_version(bundle)
    name = models.meta.get("map_version")
    return (
        load_map_version(bundle, name) if name else legacy_map_version(bundle, list(models.models))
    )


@dataclass
class MapRuntime:
    root: Path
    locate: FixService
    localizer_config: LocalizerConfig = field(default_factory=LocalizerConfig)
    limits: ImageLimits = field(default_factory=ImageLimits)
    pinned_version: str | None = None
    follow_interval_s: float = 5.0
    _marker: float | None = None
    _checked: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _following: threading.Thread | None = None

    @classmethod
    def load(
        cls,
        map_dir: Path,
        localizer_config: LocalizerConfig | None = None,
        limits: ImageLimits | None = None,
        version: str | None = None,
    ) -> MapRuntime:
        config, limits = localizer_config or LocalizerConfig(), limits or ImageLimits()
        store = ErrorModelStore(open_bundle(map_dir).error_models_dir)
        marker = store.current_marker_mtime()
        served = _load_served(map_dir, version, config, limits)
        if served.models is None:
            log.warning("map %s has no error models yet: /v1/localize answers 503", map_dir)
        rt = cls(Path(map_dir), served, config, limits, pinned_version=version, _marker=marker)
        log.info("map %s: map version %s (%d traversals), error models %s",
                 rt.bundle.manifest.name, served.map_version, len(served.localizer.traversals),
                 served.models.version if served.models else None)  # fmt: skip
        return rt

    @property
    def bundle(self) -> MapBundle:
        """The bundle as the served version opened it."""
        return self.locate.localizer.bundle

    @property
    def store(self) -> ErrorModelStore:
        return ErrorModelStore(self.root / "error_models")

    @property
    def models(self) -> ErrorModelSet | None:
        return self.locate.models

    @property
    def map_version(self) -> str | None:
        return self.locate.map_version

    def reload_error_models(self, version: str | None = None) -> ErrorModelSet:
        """Load ``version`` (default: CURRENT) and its map version fully, then swap both in.

        Loading a map version the replica already serves reuses its localizer.
        """
        with self._lock:
            marker = self.store.current_marker_mtime()
            served = _load_served(self.root, version, self.localizer_config, self.limits,
                                  reuse=self.locate)  # fmt: skip
            if served.models is None:
                raise FileNotFoundError(f"{self.store.root}: no error-model version to load")
            self.locate = served
            self._marker = marker
            log.info("serving map version %s with error models %s", served.map_version,
                     served.models.version)  # fmt: skip
        settle_heap()  # the old version collected, the new one frozen
        return served.models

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
        """Pick up a CURRENT changed by another replica (throttled stat).

        New models on the served map version are swapped in at once (a few files); a
        new map version loads in a background thread while this one keeps serving.
        """
        now = time.monotonic()
        if self.pinned_version is not None or now - self._checked < self.follow_interval_s:
            return
        self._checked = now
        marker = self.store.current_marker_mtime()
        if marker is None or marker == self._marker or self._following is not None:
            return
        current = self.store.current()
        same_map = False
        try:
            meta = self.store.meta(current) if current else {}
            same_map = meta.get("map_version", self.map_version) == self.map_version
        except Exception:  # an unreadable version: the load below logs why
            pass
        if same_map:
            self._follow()
            return
        self._following = threading.Thread(target=self._follow, name="credloc-follow", daemon=True)
        self._following.start()

    def _follow(self) -> None:
        try:
            self.reload_error_models()
        except Exception:  # keep serving what we have; the next check retries
            log.exception("could not load the new version named in CURRENT")
        finally:
            self._following = None

    def wait_followed(self, timeout: float = 60.0) -> None:
        """Block until a background load started by :meth:`maybe_follow_current` ends."""
        thread = self._following
        if thread is not None:
            thread.join(timeout)

    def close(self) -> None:
        self.locate.localizer.close()

    def map_info(self) -> dict[str, Any]:
        served = self.locate
        m = served.localizer.bundle.manifest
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
            "served_traversals": served.localizer.traversals,
            "map_version": served.map_version,
            "error_model_version": served.models.version if served.models else None,
            "stages": sorted(m.stages),
        }


def _load_served(
    root: Path,
    version: str | None,
    config: LocalizerConfig,
    limits: ImageLimits,
    reuse: FixService | None = None,
) -> FixService:
    """The FixService of error-model ``version`` (default CURRENT) and its map version."""
    bundle = open_bundle(root, require=("features", "index"))
    models = load_current(bundle, version)
    mv = map_version_of(bundle, models)
    if reuse is not None and reuse.map_version == mv.version and models is not None:
        return reuse.with_models(models)
    localizer = Localizer.from_bundle(bundle, traversals=list(mv.traversals), config=config)
    return FixService(localizer, models, limits, mv.version)
