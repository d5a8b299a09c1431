"""Local features on disk: a serving layout read per image, and its chunked writer.

One stored copy per traversal, in ``traversals/<name>/features/``::

    layout.json       the published layout: format, format_version, preset, descriptor
                      dtype and dim, n_images, n_keypoints, the data and table file
                      names and the data size. Written last: it names whole files only.
    <gen>.bin         one record per image, in table order, each at a 16-byte boundary:
                      keypoints (n, 2) float32 | descriptors (n, D) dtype | scores (n,) f16
    <gen>.npz         the table: image_id (N,), offset (N,) int64 (byte offset of each
                      record), count (N,) int64 (keypoints), image_size (N, 2) int64 (w, h)
    chunks/<key>.npz  extraction output waiting to be published (removed by publish)

A query reads the records of its candidates only (:class:`FeatureStore`, one
``pread`` per image of ~136 KB at 1024 XFeat keypoints); a server holds the small
tables, never the records, beyond a bounded :class:`FeatureCache`. ``pread`` rather
than ``numpy.memmap``: the copy is the same, but touched map pages never count
against the process (RSS stays the cache plus the models), and a re-published
layout is a new ``<gen>`` file, so an open reader keeps reading the one it opened.
hloc's ``features.h5`` (one HDF5 group per image) is the exchange format:
:mod:`app.storage.hloc_features` converts it in and exports it on demand.

Writing (a build step, a Dask task, a conversion) goes through
:class:`app.storage.feature_writer.FeatureStoreWriter`::

    w = bundle.feature_writer(t, preset.name, preset.dtype)   # rows = the table's order
    for rows in w.chunks(w.todo_rows(), 64):   # rows not yet published nor in a chunk
        key = w.chunk_key(rows)                # names the inputs: rows, their ids, preset
        if not w.has_chunk(key):               # a rerun (or a retried task) skips it
            w.write_chunk(rows, [extract(r) for r in rows])   # atomic, under key
    w.publish()                                # every row covered: one new <gen>

A task needs only the bundle path, the traversal and its rows: it opens the bundle,
makes the writer and writes its chunk; nothing large travels back. ``write_chunk``
goes through a temporary file and ``os.replace``: a killed task
leaves no chunk or a whole one, never a torn one. Tasks for different chunks may run
at once in separate processes; ``publish`` runs once, after all of them, in one
process. It takes every row from a chunk whose ids match the table (else from the
layout already published, matched by image id, so adding images to a table extracts
only those), writes the new ``<gen>`` files, replaces ``layout.json``, then deletes
the chunks and the previous generation. A kill at any point leaves the previous
layout served and the chunks in place; the next ``publish`` finishes the job.
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.features.base import LocalFeatureSet

LAYOUT_FORMAT = "credloc-features"
LAYOUT_FORMAT_VERSION = 2  # 1 was one features.h5 per traversal (now hloc_features.py)
LAYOUT_FILE = "layout.json"
CHUNKS_DIR = "chunks"
ALIGN = 16
IntArray = npt.NDArray[np.int64]


class FeatureFileError(Exception):
    """Features that are missing, unreadable, from another preset or too new."""


class FeaturesNotConverted(FeatureFileError):
    """A traversal whose features exist only as features.h5 (no serving layout yet)."""


def is_published(directory: str | Path) -> bool:
    return (Path(directory) / LAYOUT_FILE).is_file()


def _check_layout(meta: dict[str, Any], where: Path, preset: str | None) -> None:
    if meta.get("format") != LAYOUT_FORMAT:
        raise FeatureFileError(f"{where}: not a credloc feature layout")
    version = int(meta.get("format_version", 0))
    if version > LAYOUT_FORMAT_VERSION:
        raise FeatureFileError(
            f"{where}: features format {version} is newer than supported "
            f"({LAYOUT_FORMAT_VERSION}); upgrade credloc or rebuild the map"
        )
    if preset is not None and meta.get("preset") != preset:
        raise FeatureFileError(
            f"{where}: features were extracted with preset {meta.get('preset')!r}, not "
            f"{preset!r}; rebuild the map with one preset"
        )


class FeatureStore:
    """One traversal's published features, read per image (thread-safe).

    Open with :meth:`open`. ``counts`` and ``image_sizes`` (N,) / (N, 2) are in
    memory; records are read with ``os.preadv`` on demand.
    """

    def __init__(self, directory: Path, meta: dict[str, Any], table: dict[str, np.ndarray]) -> None:
        self.directory = directory
        self.meta = meta
        self.preset = str(meta["preset"])
        self.dtype = np.dtype(meta["descriptor_dtype"])
        self.dim = int(meta["dim"])
        self.image_ids: npt.NDArray[np.str_] = table["image_id"]
        self.offsets: IntArray = table["offset"]
        self.counts: IntArray = table["count"]
        self.image_sizes: IntArray = table["image_size"]
        self.data_path = directory / str(meta["data"])
        self._fd = -1
        self._reading = 0  # reads in flight: close() waits for them (a freed fd is reused)
        self._closing = False
        self._fd_lock = threading.Lock()
        self._fd = os.open(self.data_path, os.O_RDONLY)
        self._index: dict[str, int] | None = None

    @classmethod
    def open(
        cls,
        directory: str | Path,
        preset: str | None = None,
        image_ids: Sequence[str] | np.ndarray | None = None,
    ) -> FeatureStore:
        """Open a published layout; check its preset and (when given) its image ids.

        Raises :class:`FeaturesNotConverted` when only ``features.h5`` is there,
        :class:`FeatureFileError` for anything else missing, broken or mismatched.
        """
        directory = Path(directory)
        path = directory / LAYOUT_FILE
        if not path.is_file():
            if (directory.parent / "features.h5").is_file():
                bundle = directory.parent.parent.parent
                raise FeaturesNotConverted(
                    f"{directory.parent}: features are stored as features.h5 only; run "
                    f"`credloc build-map {bundle}` once to convert them to the serving "
                    "layout (nothing is extracted again)"
                )
            raise FeatureFileError(f"{path}: no published features; run `credloc build-map`")
        for attempt in range(3):
            try:
                store = cls._open_published(directory, preset)
                break
            except FileNotFoundError:
                if attempt == 2:  # a publish replaced the generation we read: read again
                    raise FeatureFileError(f"{path}: layout files keep vanishing") from None
        if image_ids is not None and not np.array_equal(
            np.asarray(image_ids, dtype=np.str_), store.image_ids
        ):
            store.close()
            raise FeatureFileError(
                f"{path}: image ids differ from the traversal's table; run `credloc build-map`"
            )
        return store

    @classmethod
    def _open_published(cls, directory: Path, preset: str | None) -> FeatureStore:
        path = directory / LAYOUT_FILE
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
            _check_layout(meta, path, preset)
            with np.load(directory / str(meta["table"]), allow_pickle=False) as z:
                table = {k: z[k] for k in ("image_id", "offset", "count", "image_size")}
            store = cls(directory, meta, table)
        except FileNotFoundError:
            raise
        except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
            raise FeatureFileError(f"{path}: unreadable feature layout ({exc})") from exc
        size = os.fstat(store._fd).st_size
        if size != int(meta["data_bytes"]) or len(table["count"]) != int(meta["n_images"]):
            store.close()
            raise FeatureFileError(f"{path}: data file truncated or from another layout")
        return store

    def __len__(self) -> int:
        return len(self.counts)

    def close(self) -> None:
        """Close the data file once the reads in flight are done; later reads fail."""
        if self._fd < 0:
            return
        with self._fd_lock:
            self._closing = True
            if self._reading == 0 and self._fd >= 0:
                os.close(self._fd)
                self._fd = -1

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def row_of(self, image_id: str) -> int:
        if self._index is None:
            self._index = {str(i): r for r, i in enumerate(self.image_ids)}
        try:
            return self._index[image_id]
        except KeyError:
            raise FeatureFileError(
                f"{self.directory}: no features for image {image_id!r}"
            ) from None

    def _n(self, row: int, max_keypoints: int | None) -> int:
        n = int(self.counts[row])
        return n if max_keypoints is None else min(n, int(max_keypoints))

    def read(self, row: int, max_keypoints: int | None = None) -> LocalFeatureSet:
        """Image ``row``'s features (descriptors in their stored dtype), best rows first.

        ``max_keypoints`` keeps the best that many, reading no more than they need.
        """
        if not 0 <= row < len(self.counts):
            raise IndexError(f"{self.directory}: row {row} outside 0..{len(self.counts) - 1}")
        count, n = int(self.counts[row]), self._n(row, max_keypoints)
        base = int(self.offsets[row])
        kp = np.empty((n, 2), np.float32)
        desc = np.empty((n, self.dim), self.dtype)
        scores = np.empty(n, np.float16)
        with self._fd_lock:
            if self._closing:
                raise FeatureFileError(f"{self.data_path}: read after close")
            self._reading += 1
        try:
            if n == count:  # the whole record: one read
                self._pread([kp, desc, scores], base)
            else:  # the first n rows of each block
                self._pread([kp], base)
                self._pread([desc], base + 8 * count)
                self._pread([scores], base + count * (8 + self.dim * self.dtype.itemsize))
        finally:
            with self._fd_lock:
                self._reading -= 1
                if self._closing and self._reading == 0 and self._fd >= 0:
                    os.close(self._fd)
                    self._fd = -1
        return LocalFeatureSet(kp, desc, scores.astype(np.float32), self.image_sizes[row])

    def _pread(self, arrays: list[np.ndarray], offset: int) -> None:
        views = [a.data.cast("B") for a in arrays if a.size]
        want = sum(v.nbytes for v in views)
        got = os.preadv(self._fd, views, offset) if views else 0
        if got != want:
            raise FeatureFileError(f"{self.data_path}: short read ({got} of {want} bytes)")

    def iter(self, rows: Sequence[int] | None = None) -> Iterator[tuple[str, LocalFeatureSet]]:
        """(image_id, features) for ``rows`` (default: all, in table order)."""
        for r in range(len(self)) if rows is None else rows:
            yield str(self.image_ids[r]), self.read(int(r))


@dataclass(frozen=True, slots=True)
class CacheStats:
    hits: int
    misses: int
    entries: int
    bytes: int
    max_bytes: int


class FeatureCache:
    """Least-recently-used features of map images, bounded in bytes (thread-safe).

    ``max_bytes`` 0 disables caching (every request reads its candidates).
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max(0, int(max_bytes))
        self._items: OrderedDict[Any, tuple[LocalFeatureSet, int]] = OrderedDict()
        self._bytes = self._hits = self._misses = 0
        self._lock = threading.Lock()

    def get(self, key: Any, load: Callable[[], LocalFeatureSet]) -> LocalFeatureSet:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                self._hits += 1
                return item[0]
            self._misses += 1
        feats = load()  # outside the lock: reads of different images overlap
        size = feats.keypoints.nbytes + feats.descriptors.nbytes + feats.scores.nbytes
        if size > self.max_bytes:
            return feats
        with self._lock:
            if key not in self._items:
                self._items[key] = (feats, size)
                self._bytes += size
            while self._bytes > self.max_bytes:
                _, (_, dropped) = self._items.popitem(last=False)
                self._bytes -= dropped
        return feats

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(self._hits, self._misses, len(self._items), self._bytes,
                              self.max_bytes)  # fmt: skip
