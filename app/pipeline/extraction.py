"""build-map's extraction as cluster tasks: chunks of images of one traversal.

A task (:func:`extract_chunk`) opens the bundle on the worker, extracts its rows with
the preset's extractor (one thread; the extractor is kept per worker process) and
writes them through the traversal's feature writer (``app/storage/feature_writer.py``:
one chunk, atomically, under a key naming rows, ids and preset). With a dense-VLAD
preset it also writes the rows' un-projected VLADs, atomically, under
``traversals/<t>/vlad_chunks/<vocabulary id>-<rows>.npz``. The client then folds those
into the traversal's VLAD cache and publishes the feature layout once per traversal.
A killed build resumes from the chunks on disk; nothing large travels through the
scheduler. The chunks and their keys are the ones the in-process loop writes, so a
build can be resumed either way.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from app.domain.features.base import LocalFeatures, LocalFeatureSet
from app.domain.features.presets import FeaturePreset, get_preset, make_extractor
from app.domain.features.vlad import vlad
from app.domain.imageio import ImageLimits, load_image
from app.domain.threads import single_threaded
from app.pipeline.cluster import Task, task_key
from app.storage.atomic import atomic_write
from app.storage.bundle import MapBundle, open_bundle
from app.storage.globals import RawVladCache, load_vocabulary, vocabulary_id

VLAD_CHUNKS = "vlad_chunks"


def raw_chunk_path(bundle: MapBundle, traversal: str, vocab: str, rows: Sequence[int]) -> Path:
    """Where a task leaves the raw VLADs of ``rows`` made with centroids ``vocab``."""
    digest = hashlib.sha256(json.dumps([vocab, [int(r) for r in rows]]).encode()).hexdigest()[:12]
    name = f"{vocab}-{int(rows[0]):07d}-{int(rows[-1]):07d}-{digest}.npz"
    return bundle.traversal_dir(traversal) / VLAD_CHUNKS / name


def fold_raw_chunks(bundle: MapBundle, traversal: str, cache: RawVladCache, vocab: str) -> int:
    """Copy the finished VLAD chunks of ``vocab`` into the traversal's cache, then delete
    them (and any left by other centroids). Returns the rows folded in."""
    folder = bundle.traversal_dir(traversal) / VLAD_CHUNKS
    if not folder.is_dir():
        return 0
    n = 0
    for path in sorted(folder.glob(f"{vocab}-*.npz")):
        with np.load(path, allow_pickle=False) as z:
            for r, v in zip(z["rows"], z["raw"], strict=True):
                cache.write(int(r), v)
                n += 1
    cache.flush()
    for path in folder.glob("*.npz"):
        path.unlink(missing_ok=True)
    return n


_extractors: dict[tuple[str, str], LocalFeatures] = {}
_extractors_lock = threading.Lock()


def _worker_extractor(preset: FeaturePreset, device: str) -> LocalFeatures:
    with _extractors_lock:
        key = (preset.name, device)
        if key not in _extractors:
            _extractors[key] = make_extractor(preset, device=device)
        return _extractors[key]


def extract_chunk(
    bundle_root: str,
    traversal: str,
    feature_rows: list[int],
    raw_rows: list[int],
    preset_name: str,
    vocab: str | None,
    device: str = "cpu",
    limits: ImageLimits | None = None,
) -> int:
    """Task: the local features of ``feature_rows`` (one writer chunk) and the raw dense
    VLADs of ``raw_rows`` (centroids with id ``vocab``). Returns the images extracted
    (0 when both outputs were already there: a retry, or a resumed build)."""
    single_threaded()
    bundle = open_bundle(bundle_root)
    p = get_preset(preset_name)
    writer = bundle.feature_writer(traversal, p.name, p.dtype)
    key = writer.chunk_key(feature_rows) if feature_rows else None
    need_features = key is not None and not writer.has_chunk(key)
    raw_out = raw_chunk_path(bundle, traversal, vocab, raw_rows) if vocab and raw_rows else None
    need_raw = raw_out is not None and not raw_out.is_file()
    dense = set(raw_rows) if need_raw else set()
    todo = sorted((set(feature_rows) if need_features else set()) | dense)
    if not todo:
        return 0
    centroids = None
    if need_raw:
        centroids = load_vocabulary(bundle.vocabulary_dir).centroids
        if vocabulary_id(centroids) != vocab:
            raise RuntimeError(f"{bundle.root}: the vocabulary changed during the build")
    extractor = _worker_extractor(p, device)
    feats: dict[int, LocalFeatureSet] = {}
    raws: dict[int, np.ndarray] = {}
    for i in todo:
        image = load_image(bundle.image_path(traversal, i).read_bytes(), p.long_side, limits)
        f = extractor.extract(image, p.max_keypoints, i in dense)
        feats[i] = f
        if i in dense and f.dense is not None and centroids is not None:
            raws[i] = vlad(f.dense, centroids)
    if raw_out is not None and need_raw:
        arr = np.stack([raws[i] for i in raw_rows]).astype(np.float16)
        rows = np.asarray(raw_rows, np.int64)
        atomic_write(raw_out, lambda fh: np.savez(fh, rows=rows, raw=arr))
    if key is not None and need_features:
        writer.write_chunk(feature_rows, [feats[i] for i in feature_rows], key)
    return len(todo)


def extraction_tasks(
    bundle: MapBundle, traversal: str, preset: FeaturePreset, sparse: set[int], raw: set[int],
    vocab: str | None, chunk: int, device: str = "cpu", limits: ImageLimits | None = None,
) -> list[Task]:  # fmt: skip
    """One task per chunk of ``chunk`` rows of ``sparse`` (features) | ``raw`` (VLADs)."""
    writer = bundle.feature_writer(traversal, preset.name, preset.dtype)
    tasks = []
    for rows in writer.chunks(sorted(sparse | raw), chunk):
        f, d = [r for r in rows if r in sparse], [r for r in rows if r in raw]
        tasks.append(Task(
            task_key("extract", bundle.root.resolve(), traversal, preset.name, vocab, rows),
            extract_chunk,
            (str(bundle.root), traversal, f, d, preset.name, vocab, device, limits),
            f"{traversal} [{rows[0]}:{rows[-1] + 1}]",
        ))  # fmt: skip
    return tasks
