"""build-map: local features, VLAD vocabulary + PCA, global descriptors, FAISS indexes.

Stages, each recorded in the manifest when complete:

``features``
    Every image of every traversal through :func:`app.domain.imageio.load_image`
    and the preset's extractor into ``traversals/<t>/features/``, the serving layout
    of :mod:`app.storage.features`: chunks of ``chunk_images`` images, each written
    atomically by a cluster task (``app/pipeline/extraction.py``; in this process
    when an extractor object is given), then one publish per traversal. Resumable: images already published
    or in a chunk are skipped, so a killed build continues where it stopped. A
    bundle from before that layout (``features.h5``) is converted, not re-extracted,
    and its features.h5 removed (one stored copy; ``credloc export-features`` writes
    it again on demand).
``index``
    VLAD centroids (k-means) and PCA learned from the *database*-role traversals
    only (query-role traversals never shape the map), then the global descriptor
    of every image (all traversals, so any can be searched or held out) into
    ``global.npy`` and one FAISS index per traversal. Skipped when the recorded
    index stage matches the current features and settings.

With a dense-VLAD preset (``global_source == "dense"``, the XFeat default) the VLAD
input is the extractor's dense descriptor grid, which only exists during a forward
pass. The centroids are therefore learned first, from a pilot sample of database
images, and the un-projected VLAD of every image is computed in the same pass that
extracts its local features and cached (``vlad_raw.h5``) for the PCA. A change of
the training traversals (e.g. a traversal re-roled as query) relearns the centroids
and recomputes the dense VLADs, but never the stored local features.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from app.domain.features.base import LocalFeatures
from app.domain.features.presets import DEFAULT_PRESET, FeaturePreset, get_preset, make_extractor
from app.domain.features.vlad import VladVocabulary, learn_centroids, learn_pca, vlad
from app.domain.imageio import ImageLimits, load_image
from app.domain.retrieval.faiss_index import build_index
from app.domain.threads import configure_torch_threads, one_thread
from app.pipeline.cluster import BatchCluster, Progress, batch_cluster
from app.pipeline.extraction import extraction_tasks, fold_raw_chunks
from app.storage.bundle import BundleError, MapBundle, open_bundle
from app.storage.feature_writer import FeatureStoreWriter
from app.storage.features import FeatureFileError
from app.storage.globals import (
    RawVladCache,
    load_vocabulary,
    save_global_descriptors,
    save_index,
    save_vocabulary,
    vocabulary_checksum,
    vocabulary_id,
)
from app.storage.hloc_features import import_hloc

KMEANS_POOL = 200_000  # descriptors pooled for k-means
FEATURE_CHUNK = 64  # images per feature chunk: what a killed build loses at most
log = logging.getLogger("credloc.mapbuild")


@dataclass(frozen=True, slots=True)
class IndexSettings:
    """How the global descriptors and indexes are built (recorded in the manifest)."""

    vocab_size: int = 64
    pca_dim: int | None = 512  # 512 fp32 = 2 KB per image
    whiten: bool = False  # see app/domain/features/vlad.py for the measurement
    index_kind: str = "flat"
    seed: int = 0
    kmeans_images: int = 1000  # images sampled for k-means
    pca_images: int = 20_000  # images sampled for PCA


class _Build:
    """One build run: the bundle, preset, settings and a lazily created extractor."""

    def __init__(
        self,
        bundle: MapBundle,
        preset: FeaturePreset,
        settings: IndexSettings,
        progress: bool,
        extractor: LocalFeatures | None,
        device: str,
        limits: ImageLimits | None,
        chunk_images: int = FEATURE_CHUNK,
    ) -> None:
        self.bundle, self.preset, self.settings = bundle, preset, settings
        self.chunk_images = max(1, int(chunk_images))
        self.progress, self.device, self.limits = progress, device, limits
        self._extractor = extractor
        self.dense = preset.global_source == "dense"
        self.cluster: BatchCluster | None = None  # extraction tasks go here when set
        self.on_progress: Progress | None = None  # (done, total, item) of those tasks

    @property
    def extractor(self) -> LocalFeatures:
        if self._extractor is None:
            self._extractor = make_extractor(self.preset, device=self.device)
        if self.dense and not self._extractor.has_dense:
            raise ValueError(f"preset {self.preset.name!r} needs an extractor with dense output")
        return self._extractor

    def image(self, traversal: str, row: int) -> np.ndarray:
        path = self.bundle.image_path(traversal, row)
        return load_image(path.read_bytes(), self.preset.long_side, self.limits)

    def training(self) -> list[str]:
        return self.bundle.traversal_names(role="database") or self.bundle.traversal_names()

    def vocab_signature(self) -> dict[str, Any]:
        s = self.settings
        return {"preset": self.preset.name, "global_source": self.preset.global_source,
                "trained_on": self.training(), "vocab_size": s.vocab_size, "seed": s.seed,
                "kmeans_images": s.kmeans_images,
                "n_train_images": {t: len(self.bundle.table(t)) for t in self.training()}}  # fmt: skip

    def index_signature(self) -> dict[str, Any]:
        return {
            **self.vocab_signature(),
            **asdict(self.settings),
            "n_images": _n_images(self.bundle),
        }


def resolve_preset(bundle: MapBundle, preset: str | None) -> FeaturePreset:
    """The preset to build with: the argument, else the bundle's, else the default.

    A bundle whose features were extracted with one preset refuses another: mixing
    descriptor spaces would make every match meaningless.
    """
    recorded = bundle.manifest.feature_preset
    name = preset or recorded or DEFAULT_PRESET
    if recorded and name != recorded and "features" in bundle.manifest.stages:
        raise BundleError(
            f"{bundle.root}: features were built with preset {recorded!r}; "
            f"refusing {name!r} (rebuild the bundle from its images to change presets)"
        )
    return get_preset(name)


def build_map(
    bundle_root: str | Path,
    preset: str | None = None,
    progress: bool = True,
    *,
    settings: IndexSettings | None = None,
    rebuild_index: bool = False,
    device: str = "cpu",
    torch_threads: int | None = None,
    limits: ImageLimits | None = None,
    extractor: LocalFeatures | None = None,
    chunk_images: int = FEATURE_CHUNK,
    keep_vocabulary: bool = False,
    scheduler: str | None = None,
    n_workers: int | None = None,
    cluster: BatchCluster | None = None,
    on_progress: Progress | None = None,
) -> dict[str, Any]:
    """Build (or finish building) a map bundle's features and indexes.

    Parameters
    ----------
    bundle_root
        The bundle folder (images and tables already imported).
    preset
        Feature preset name; None uses the bundle's recorded preset or the default.
    progress
        Show tqdm progress bars.
    settings
        Vocabulary / PCA / index settings (:class:`IndexSettings`).
    rebuild_index
        Recompute the index stage even when a matching one is recorded.
    extractor
        Use this extractor instead of the preset's, in this process (tests count calls
        with it). Without one, extraction runs as tasks (``app/pipeline/extraction.py``)
        on ``cluster``, the Dask ``scheduler`` given, or an embedded LocalCluster of
        ``n_workers`` (default: one per core), started only when there is work.
    chunk_images
        Images per feature chunk (written atomically; a kill loses at most one).
    on_progress
        Called with (done, total, item) as extraction tasks finish (a job's progress).
    keep_vocabulary
        Keep the bundle's vocabulary and PCA (even if the database traversals changed):
        only traversals without global descriptors from it are extracted and indexed,
        and the others' descriptors, indexes and cross-validation records stay valid.
        The summary's ``vocabulary_fit`` says, per new traversal, how well the kept
        vocabulary describes it (``app.pipeline.incremental.vocabulary_fit``).

    Returns
    -------
    dict
        Summary: preset, per-traversal extracted/skipped counts (local features),
        whether the index stage ran, bytes per image on disk, seconds.
    """
    t0 = time.perf_counter()
    bundle = open_bundle(bundle_root)
    p = resolve_preset(bundle, preset)
    configure_torch_threads(torch_threads)
    if bundle.manifest.feature_preset != p.name:
        bundle.update_manifest(feature_preset=p.name)
    run = _Build(bundle, p, settings or IndexSettings(), progress, extractor, device, limits,
                 chunk_images)  # fmt: skip
    run.on_progress = on_progress
    with ExitStack() as stack:
        if extractor is None:
            run.cluster = cluster or stack.enter_context(batch_cluster(scheduler, n_workers))
        if keep_vocabulary:
            from app.pipeline.incremental import build_keeping_vocabulary

            return build_keeping_vocabulary(run, t0)
        with one_thread():  # the vocabulary is the same bits in any process (domain/threads)
            centroids = dense_centroids(run, rebuild_index) if run.dense else None
        counts = extract_features(run, centroids)
    _record_features(run, counts)
    with one_thread():
        index_ran = build_index_stage(run, centroids, rebuild_index)
    return {
        "preset": p.name,
        "extracted": {t: c[0] for t, c in counts.items()},
        "skipped": {t: c[1] for t, c in counts.items()},
        "index": "built" if index_ran else "up to date",
        "bytes_per_image": _bytes_per_image(bundle),
        "seconds": round(time.perf_counter() - t0, 2),
    }


def _record_features(run: _Build, counts: dict[str, tuple[int, int]]) -> None:
    bundle = run.bundle
    recorded = bundle.manifest.stages.get("features", {})
    if any(c[0] for c in counts.values()) or recorded.get("n_images") != _n_images(bundle):
        # a conversion (or a rerun) extracts nothing: the stage stays as it was
        bundle.set_stage("features", {"preset": run.preset.name, "n_images": _n_images(bundle),
                                      "bytes_per_image": _bytes_per_image(bundle)["features"],
                                      "completed_at": _now()})  # fmt: skip


# -- local features (and dense VLADs) ---------------------------------------------------
def _cache(run: _Build, traversal: str, centroids: np.ndarray) -> RawVladCache:
    path = run.bundle.traversal_dir(traversal) / RawVladCache.FILE
    n, dim = len(run.bundle.table(traversal)), centroids.size
    return RawVladCache(path, n, dim, vocabulary_id(centroids))


def extract_features(
    run: _Build, centroids: np.ndarray | None, raw_for: set[str] | None = None
) -> dict[str, tuple[int, int]]:
    """Fill every traversal's feature layout (and the dense-VLAD cache of the traversals
    in ``raw_for``, default all).

    Returns {traversal: (extracted, skipped)}. Features an older bundle holds in
    features.h5 are converted first (counted as skipped: nothing is extracted again).
    """
    todo: dict[str, tuple[FeatureStoreWriter, set[int], set[int]]] = {}
    for t in run.bundle.traversal_names():
        writer = run.bundle.feature_writer(t, run.preset.name, run.preset.dtype)
        _convert_hloc(run, t, writer)
        sparse = set(writer.todo_rows().tolist())
        raw: set[int] = set()
        if centroids is not None and (raw_for is None or t in raw_for):
            with _cache(run, t, centroids) as cache:
                fold_raw_chunks(run.bundle, t, cache, vocabulary_id(centroids))  # a killed run's
                raw = set(np.flatnonzero(~cache.done()).tolist())
        todo[t] = (writer, sparse, raw)
    total = sum(len(run.bundle.table(t)) for t in todo)
    remaining = sum(len(s | r) for _, s, r in todo.values())
    result = {t: (0, len(run.bundle.table(t)) - len(s)) for t, (_, s, _) in todo.items()}
    with tqdm(total=total, initial=total - remaining, desc="features", unit="img",
              disable=not run.progress or remaining == 0) as bar:  # fmt: skip
        if run.cluster is not None:
            result.update(_extract_on_cluster(run, todo, centroids, bar))
        for t, (writer, sparse, raw) in todo.items():
            if run.cluster is None and (sparse or raw):
                result[t] = _extract_traversal(run, t, writer, sparse, raw, centroids, bar)
            if not writer.up_to_date():
                writer.publish()
            _drop_hloc(run.bundle, t)
    return result


def _extract_on_cluster(
    run: _Build,
    todo: dict[str, tuple[FeatureStoreWriter, set[int], set[int]]],
    centroids: np.ndarray | None,
    bar: tqdm,
) -> dict[str, tuple[int, int]]:
    """Extract ``todo`` as cluster tasks (chunks of ``run.chunk_images``), fold the raw
    VLAD chunks into each traversal's cache; {traversal: (extracted, skipped)}."""
    assert run.cluster is not None
    vocab = vocabulary_id(centroids) if centroids is not None else None
    tasks = [task for t, (_, sparse, raw) in todo.items()
             for task in extraction_tasks(run.bundle, t, run.preset, sparse, raw, vocab,
                                          run.chunk_images, run.device, run.limits)]  # fmt: skip
    images = {task.label: len(set(task.args[2]) | set(task.args[3])) for task in tasks}

    def advance(done: int, total: int, label: str) -> None:  # the bar counts images
        bar.update(images.pop(label, 0))
        if run.on_progress is not None:
            run.on_progress(done, total, label)

    run.cluster.run(tasks, advance)
    for t, (_, _, raw) in todo.items():
        if raw and centroids is not None:
            with _cache(run, t, centroids) as cache:
                fold_raw_chunks(run.bundle, t, cache, vocab or "")
    return {t: (len(sparse), len(run.bundle.table(t)) - len(sparse))
            for t, (_, sparse, _) in todo.items()}  # fmt: skip


def _convert_hloc(run: _Build, traversal: str, writer: FeatureStoreWriter) -> None:
    """Chunk what an older bundle's features.h5 (or its .partial) holds, unextracted."""
    h5 = run.bundle.hloc_features_path(traversal)
    for path in (h5, h5.with_name(h5.name + ".partial")):
        if not path.is_file():
            continue
        try:
            n = import_hloc(path, writer, chunk=run.chunk_images * 4)
        except FeatureFileError as exc:
            if path == h5:
                raise
            log.warning("ignoring %s (%s)", path, exc)  # killed old-style writes: extract
            continue
        if n:
            log.info("%s: %d images converted from %s to the serving layout", traversal, n,
                     path.name)  # fmt: skip


def _drop_hloc(bundle: MapBundle, traversal: str) -> None:
    # one stored copy: once published, features.h5 is what `export-features` makes
    h5 = bundle.hloc_features_path(traversal)
    for path in (h5, h5.with_name(h5.name + ".partial")):
        path.unlink(missing_ok=True)


def _extract_traversal(
    run: _Build,
    traversal: str,
    writer: FeatureStoreWriter,
    sparse: set[int],
    raw: set[int],
    centroids: np.ndarray | None,
    bar: tqdm,
) -> tuple[int, int]:
    table = run.bundle.table(traversal)
    p = run.preset
    extracted = 0
    cache = _cache(run, traversal, centroids) if centroids is not None and raw else None
    try:
        for rows in writer.chunks(sorted(sparse | raw), run.chunk_images):
            feats = []
            for i in rows:
                f = run.extractor.extract(run.image(traversal, i), p.max_keypoints, i in raw)
                feats.append(f)
                if cache is not None and i in raw and f.dense is not None:
                    cache.write(i, vlad(f.dense, centroids))  # type: ignore[arg-type]
                bar.update(1)
            local = [(i, f) for i, f in zip(rows, feats, strict=True) if i in sparse]
            if local:
                writer.write_chunk([i for i, _ in local], [f for _, f in local])
                extracted += len(local)
            if cache is not None:
                cache.flush()
    finally:
        if cache is not None:
            cache.close()
    return extracted, len(table) - extracted


# -- vocabulary ---------------------------------------------------------------------------
def _sample_rows(bundle: MapBundle, traversals: Sequence[str], n: int) -> dict[str, list[int]]:
    """About ``n`` rows spread evenly along each traversal (deterministic)."""
    total = sum(len(bundle.table(t)) for t in traversals)
    out: dict[str, list[int]] = {}
    for t in traversals:
        size = len(bundle.table(t))
        m = max(1, min(size, round(n * size / max(total, 1))))
        out[t] = sorted(set(np.linspace(0, size - 1, m).round().astype(int).tolist()))
    return out


def _pool(sets: Iterator[np.ndarray], per_image: int, rng: np.random.Generator) -> np.ndarray:
    return np.concatenate([d if len(d) <= per_image else d[rng.choice(len(d), per_image, replace=False)]
                           for d in sets])  # fmt: skip


def dense_centroids(run: _Build, force: bool = False) -> np.ndarray:
    """Centroids for dense VLAD: the saved ones if their signature matches, else a pilot.

    The pilot extracts the dense grids of an even sample of the database images
    (at most ``kmeans_images``) and runs k-means on a pool of ``KMEANS_POOL`` of
    their descriptors. The centroids are saved at once (vocabulary without PCA)
    so a killed build does not redo the pilot.
    """
    signature = run.vocab_signature()
    vdir = run.bundle.vocabulary_dir
    if not force and (vdir / "vocabulary.json").exists():
        vocab = load_vocabulary(vdir)
        if vocab.meta.get("signature") == signature:
            return vocab.centroids
    _forget_index(run.bundle)
    rows = _sample_rows(run.bundle, run.training(), run.settings.kmeans_images)
    n = sum(len(v) for v in rows.values())
    rng = np.random.default_rng(run.settings.seed)
    grids = (run.extractor.extract(run.image(t, i), 1, dense=True).dense
             for t, idx in rows.items() for i in tqdm(idx, desc="vocabulary", unit="img",
                                                        disable=not run.progress))  # fmt: skip
    pool = _pool((g for g in grids if g is not None), max(1, KMEANS_POOL // n), rng)
    centroids = learn_centroids(pool, k=run.settings.vocab_size, seed=run.settings.seed)
    meta = {"signature": signature, "stage": "centroids", "created_at": _now()}
    save_vocabulary(vdir, VladVocabulary(centroids, meta=meta))
    return centroids


def _stored_descriptors(bundle: MapBundle, rows: dict[str, list[int]]) -> Iterator[np.ndarray]:
    for t, idx in rows.items():
        with bundle.feature_store(t) as store:
            for _, feats in store.iter(idx):
                yield feats.descriptors.astype(np.float32)


def keypoint_centroids(run: _Build) -> np.ndarray:
    """Centroids for keypoint VLAD from a sample of the stored local descriptors."""
    rows = _sample_rows(run.bundle, run.training(), run.settings.kmeans_images)
    per_image = max(1, KMEANS_POOL // max(1, sum(len(v) for v in rows.values())))
    pool = _pool(_stored_descriptors(run.bundle, rows), per_image,
                 np.random.default_rng(run.settings.seed))  # fmt: skip
    return learn_centroids(pool, k=run.settings.vocab_size, seed=run.settings.seed)


def _raw_vlads(
    run: _Build, traversal: str, centroids: np.ndarray, rows: Sequence[int] | np.ndarray
) -> np.ndarray:
    """Un-projected VLADs (len(rows), k*D) of one traversal, from the cache or the features."""
    if run.dense:
        with _cache(run, traversal, centroids) as cache:
            return cache.read(np.asarray(rows, np.int64))
    sub = {traversal: list(rows)}
    return np.stack([vlad(d, centroids) for d in _stored_descriptors(run.bundle, sub)])


# -- index stage --------------------------------------------------------------------------
def learn_vocabulary(run: _Build, centroids: np.ndarray | None) -> VladVocabulary:
    """Centroids (given, or from stored keypoints) plus PCA on database VLADs."""
    s = run.settings
    centroids = keypoint_centroids(run) if centroids is None else centroids
    meta: dict[str, Any] = {"signature": run.vocab_signature(), "stage": "complete",
                            "preset": run.preset.name, "global_source": run.preset.global_source,
                            "trained_on": run.training(), "created_at": _now(), **asdict(s)}  # fmt: skip
    if s.pca_dim is None:
        return VladVocabulary(centroids, meta=meta)
    rows = _sample_rows(run.bundle, run.training(), s.pca_images)
    raws = np.concatenate([_raw_vlads(run, t, centroids, idx) for t, idx in rows.items()])
    mean, proj = learn_pca(raws, dim=s.pca_dim, whiten=s.whiten)
    meta["n_pca_images"] = len(raws)
    return VladVocabulary(centroids, mean, proj, meta=meta)


def build_index_stage(run: _Build, centroids: np.ndarray | None, force: bool = False) -> bool:
    """Learn PCA, write global descriptors, indexes and vocabulary; False when up to date."""
    bundle, signature = run.bundle, run.index_signature()
    files_ok = (bundle.vocabulary_dir / "vocabulary.json").exists() and all(
        bundle.index_path(t).exists() for t in bundle.traversal_names()
    )
    if (
        not force
        and files_ok
        and bundle.manifest.stages.get("index", {}).get("signature") == signature
    ):
        return False
    _forget_index(bundle)
    vocab = learn_vocabulary(run, centroids)
    for t in tqdm(
        bundle.traversal_names(), desc="global", unit="traversal", disable=not run.progress
    ):
        rows = np.arange(len(bundle.table(t)))
        vecs = vocab.project(_raw_vlads(run, t, vocab.centroids, rows))
        save_global_descriptors(bundle.global_path(t), vecs)
        save_index(
            bundle.index_path(t), build_index(vecs, run.settings.index_kind, seed=run.settings.seed)
        )
    save_vocabulary(bundle.vocabulary_dir, vocab)  # last: its presence means the index is whole
    vsha = vocabulary_checksum(bundle.vocabulary_dir)
    built = {t: {"vocabulary": vsha, "fingerprint": bundle.fingerprint(t)}
             for t in bundle.traversal_names()}  # fmt: skip
    bundle.set_stage("index", {"signature": signature, "dim": vocab.dim, "traversals": built,
                               "completed_at": _now()})  # fmt: skip
    return True


def _forget_index(bundle: MapBundle) -> None:
    # the index files are about to change: a kill from here on must not leave a
    # manifest that vouches for them
    if "index" in bundle.manifest.stages:
        stages = {k: v for k, v in bundle.manifest.stages.items() if k != "index"}
        bundle.update_manifest(stages=stages)


def _n_images(bundle: MapBundle) -> dict[str, int]:
    return {t: len(bundle.table(t)) for t in bundle.traversal_names()}


def _bytes_per_image(bundle: MapBundle) -> dict[str, float]:
    n = sum(_n_images(bundle).values()) or 1

    def size(paths: list[Path]) -> float:
        return round(sum(p.stat().st_size for p in paths if p.is_file()) / n, 1)

    names = bundle.traversal_names()
    return {
        "features": size([p for t in names for p in _tree(bundle.features_dir(t))]),
        "global": size([bundle.global_path(t) for t in names]),
        "index": size([bundle.index_path(t) for t in names]),
    }


def _tree(directory: Path) -> list[Path]:
    return list(directory.rglob("*")) if directory.is_dir() else []


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
