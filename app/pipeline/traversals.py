"""Add a traversal to a live map, or retire one, and publish the new map version.

``add_traversal`` (``credloc add-traversal BUNDLE SRC``):

1. import SRC (a folder of the ``import csv`` layout: images and ``poses.csv``) into
   ``traversals/<name>/`` with role ``pending``: replicas never serve it yet;
2. ``build-map --keep-vocabulary``: extract only its images, its global descriptors
   with the kept vocabulary and its index, and measure how well that vocabulary fits
   it (``vocabulary_fit``: a warning when it should be relearned);
3. make it a ``database`` traversal and build the error models: of the L+1 map's
   (L+1)L ordered pairs only the 2L that involve it are matched (the others' records
   are cached under keys that name their two traversals), then every model is refit
   from the stored and new records, self-checked and committed with the new map
   version. ``CURRENT`` moving is the publication: replicas load the map version and
   its models together and swap both at once.

``retire_traversal`` makes a traversal ``retired`` and refits from the records among
the rest (no matching at all); its files stay for the versions that still name it.

Both hold the error-model store's writer lock (one map change or rebuild at a time)
and resume where a killed run stopped: a ``pending`` traversal is carried on from its
extracted images, and a traversal that is ``database`` (or ``retired``) in the
manifest but not (or still) in the served map version is published again.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.domain.error_model.config import ErrorModelConfig
from app.pipeline.cluster import BatchCluster, Progress, batch_cluster
from app.pipeline.mapbuild import build_map
from app.pipeline.modelbuild import commit_models
from app.pipeline.pairs import PAIR_CHUNK_ROWS
from app.storage.bundle import BundleError, MapBundle, open_bundle
from app.storage.importers import read_traversal
from app.storage.map_versions import legacy_map_version, load_map_version
from app.storage.model_versions import ErrorModelStore

TRAVERSAL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MIN_DATABASE = 2  # error models need two traversals to cross-validate

StageProgress = Callable[[str], Progress | None]  # stage name -> its progress callback


class TraversalChangeError(BundleError):
    """An add or retire that cannot be done (the message says why; nothing changed)."""


def check_name(name: str) -> str:
    if not TRAVERSAL_NAME.match(name):
        raise TraversalChangeError(
            f"traversal name {name!r}: use 1-64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit"
        )
    return name


def served_traversals(bundle: MapBundle) -> tuple[str, ...]:
    """The traversals of the map version CURRENT's error models were fitted on."""
    store = ErrorModelStore(bundle.error_models_dir)
    current = store.current()
    meta = store.meta(current) if current else {}
    if meta.get("map_version"):
        return load_map_version(bundle, meta["map_version"]).traversals
    return legacy_map_version(bundle, meta.get("traversals")).traversals


def add_traversal(
    bundle_root: str | Path,
    src: str | Path,
    name: str | None = None,
    *,
    condition: str | None = None,
    nominal_speed: float = 1.0,
    config: ErrorModelConfig | None = None,
    self_check: bool = True,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: StageProgress | None = None,
    pair_chunk: int = PAIR_CHUNK_ROWS,
) -> dict[str, Any]:
    """Add the traversal in ``src`` to the map and publish the new map version.

    Returns a summary: name, images, the map-build summary (with ``vocabulary_fit``),
    the new error-model version (and its ``map_version``), seconds per stage.
    """
    t0 = time.perf_counter()
    name = check_name(name or Path(src).name)
    bundle = open_bundle(bundle_root, require=("features", "index"))
    store = ErrorModelStore(bundle.error_models_dir)
    seconds: dict[str, float] = {}
    with store.writer_lock(), batch_cluster(scheduler, n_workers) as cluster:
        if name in served_traversals(bundle):
            raise TraversalChangeError(f"{bundle.root}: traversal {name!r} is already served")
        if name not in bundle.traversal_names():
            table, images = read_traversal(src, name, origin=bundle.manifest.geodetic_origin,
                                           condition=condition, nominal_speed=nominal_speed)  # fmt: skip
            bundle.add_traversal(table, images, role="pending")
        elif bundle.info(name).role not in ("pending", "database"):
            raise TraversalChangeError(
                f"{bundle.root}: a {bundle.info(name).role} traversal is named {name!r}; "
                "pick another name (a retired traversal's files stay for older map versions)"
            )
        seconds["import"] = round(time.perf_counter() - t0, 2)
        t = time.perf_counter()
        built = build_map(
            bundle.root,
            progress=False,
            keep_vocabulary=True,
            cluster=cluster,
            on_progress=progress("features") if progress is not None else None,
        )
        seconds["map"] = round(time.perf_counter() - t, 2)
        bundle = open_bundle(bundle.root)
        if bundle.info(name).role == "pending":
            bundle.set_role(name, "database")
        t = time.perf_counter()
        result = _publish(bundle, {"kind": "add", "traversal": name}, config, self_check,
                          cluster, progress, pair_chunk)  # fmt: skip
        seconds["models"] = round(time.perf_counter() - t, 2)
    return {"traversal": name, "n_images": bundle.info(name).n_images, "map": built,
            "error_models": result, "map_version": result["map_version"],
            "seconds": {**seconds, "total": round(time.perf_counter() - t0, 2)}}  # fmt: skip


def retire_traversal(
    bundle_root: str | Path,
    name: str,
    *,
    config: ErrorModelConfig | None = None,
    self_check: bool = True,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: StageProgress | None = None,
) -> dict[str, Any]:
    """Stop serving ``name``: refit without it and publish the new map version."""
    t0 = time.perf_counter()
    bundle = open_bundle(bundle_root, require=("features", "index"))
    store = ErrorModelStore(bundle.error_models_dir)
    with store.writer_lock(), batch_cluster(scheduler, n_workers) as cluster:
        served = served_traversals(bundle)
        role = bundle.info(name).role if name in bundle.traversal_names() else None
        if role not in ("database", "retired") or (role == "retired" and name not in served):
            raise TraversalChangeError(f"{bundle.root}: no served traversal {name!r} to retire")
        if len([t for t in served if t != name]) < MIN_DATABASE:
            raise TraversalChangeError(
                f"{bundle.root}: retiring {name!r} would leave fewer than {MIN_DATABASE} "
                "database traversals"
            )
        if role == "database":
            bundle.set_role(name, "retired")
        result = _publish(bundle, {"kind": "retire", "traversal": name}, config, self_check,
                          cluster, progress, PAIR_CHUNK_ROWS)  # fmt: skip
    return {"traversal": name, "error_models": result, "map_version": result["map_version"],
            "seconds": {"total": round(time.perf_counter() - t0, 2)}}  # fmt: skip


def _publish(
    bundle: MapBundle,
    change: dict[str, Any],
    config: ErrorModelConfig | None,
    self_check: bool,
    cluster: BatchCluster,
    progress: StageProgress | None,
    pair_chunk: int,
) -> dict[str, Any]:
    cv = progress("cross-validation") if progress is not None else None
    return commit_models(bundle, config, cv, self_check, True, 1, cluster, pair_chunk, change)
