"""The chunked writer of a traversal's feature layout (see :mod:`app.storage.features`).

Extraction (a build loop, a Dask task, a conversion) writes chunks of images, each
atomically under a key naming its inputs; :meth:`FeatureStoreWriter.publish` then
writes the traversal's serving layout once, from the chunks and whatever the layout
already held. The module docstring of :mod:`app.storage.features` shows the calls.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from app.domain.features.base import LocalFeatureSet
from app.storage.atomic import atomic_write, atomic_write_json
from app.storage.features import (
    ALIGN,
    CHUNKS_DIR,
    LAYOUT_FILE,
    LAYOUT_FORMAT,
    LAYOUT_FORMAT_VERSION,
    FeatureFileError,
    FeatureStore,
    IntArray,
    is_published,
)


def _record_bytes(count: IntArray, dim: int, itemsize: int) -> IntArray:
    """Bytes of each record (keypoints, descriptors, scores), unpadded."""
    return np.asarray(count, np.int64) * (8 + dim * itemsize + 2)


def _offsets(sizes: IntArray) -> tuple[IntArray, int]:
    padded = (sizes + ALIGN - 1) // ALIGN * ALIGN
    ends = np.cumsum(padded)
    return (ends - padded).astype(np.int64), int(ends[-1]) if len(ends) else 0


class FeatureStoreWriter:
    """Writes one traversal's features as chunks, then publishes the layout.

    Parameters
    ----------
    directory
        ``traversals/<name>/features``.
    preset, dtype
        Feature preset name (checked against chunks and the published layout) and
        the descriptor dtype on disk.
    image_ids
        The traversal's table order: row r of the layout is ``image_ids[r]``.
    """

    def __init__(
        self, directory: str | Path, preset: str, dtype: npt.DTypeLike, image_ids: Sequence[str]
    ) -> None:
        self.directory = Path(directory)
        self.preset = preset
        self.dtype = np.dtype(dtype)
        self.image_ids = np.asarray([str(i) for i in image_ids], dtype=np.str_)

    @property
    def chunks_dir(self) -> Path:
        return self.directory / CHUNKS_DIR

    # -- chunks ------------------------------------------------------------------------
    def chunk_key(self, rows: Sequence[int]) -> str:
        """A file name for a chunk of ``rows`` that names its inputs (ids, preset, dtype)."""
        rows = [int(r) for r in rows]
        h = hashlib.sha256(json.dumps([self.preset, self.dtype.str, rows,
                                       self.image_ids[rows].tolist()]).encode())  # fmt: skip
        return f"{rows[0]:07d}-{rows[-1]:07d}-{h.hexdigest()[:12]}"

    def has_chunk(self, key: str) -> bool:
        return (self.chunks_dir / f"{key}.npz").is_file()

    def write_chunk(
        self, rows: Sequence[int], feats: Sequence[LocalFeatureSet], key: str | None = None
    ) -> Path:
        """Write the features of ``rows`` (one set per row) atomically under ``key``."""
        if len(rows) != len(feats) or not len(rows):
            raise ValueError(
                f"write_chunk needs one feature set per row ({len(rows)} rows, {len(feats)} sets)"
            )
        rows_a = np.asarray(rows, np.int64)
        if rows_a.min() < 0 or rows_a.max() >= len(self.image_ids):
            raise IndexError(f"chunk rows outside the table (0..{len(self.image_ids) - 1})")
        dims = {f.descriptor_dim for f in feats if len(f)} or {feats[0].descriptor_dim}
        if len(dims) != 1:
            raise ValueError(f"descriptor dims differ within a chunk: {sorted(dims)}")
        arrays = {
            "preset": np.asarray(self.preset), "dtype": np.asarray(self.dtype.str),
            "dim": np.asarray(dims.pop()), "rows": rows_a, "image_id": self.image_ids[rows_a],
            "count": np.array([len(f) for f in feats], np.int64),
            "image_size": np.stack([f.image_size for f in feats]).astype(np.int64),
            "keypoints": np.concatenate([f.keypoints for f in feats]).astype(np.float32),
            "descriptors": np.concatenate([f.descriptors for f in feats]).astype(self.dtype),
            "scores": np.concatenate([f.scores for f in feats]).astype(np.float16),
        }  # fmt: skip
        path = self.chunks_dir / f"{key or self.chunk_key(rows)}.npz"
        atomic_write(path, lambda fh: np.savez(fh, **cast(dict[str, Any], arrays)))
        return path

    def _chunks(self) -> Iterator[tuple[Path, dict[str, np.ndarray]]]:
        """Usable chunks (this preset and dtype, ids matching the table) with their heads."""
        for path in sorted(self.chunks_dir.glob("*.npz")):
            try:
                with np.load(path, allow_pickle=False) as z:
                    head = {
                        k: z[k] for k in ("preset", "dtype", "dim", "rows", "image_id", "count")
                    }
            except (OSError, ValueError, KeyError):
                continue  # not ours (atomic writes leave no torn chunk)
            rows = head["rows"]
            if (str(head["preset"]) == self.preset and str(head["dtype"]) == self.dtype.str
                    and rows.max() < len(self.image_ids)
                    and np.array_equal(self.image_ids[rows], head["image_id"])):  # fmt: skip
                yield path, head

    def _published(self) -> FeatureStore | None:
        if not is_published(self.directory):
            return None
        try:
            return FeatureStore.open(self.directory, preset=self.preset)
        except FeatureFileError:
            return None  # from another preset or broken: republished from chunks

    def todo_rows(self) -> IntArray:
        """Rows neither in the published layout (by image id) nor in a usable chunk."""
        done = np.zeros(len(self.image_ids), bool)
        store = self._published()
        if store is not None:
            with store:
                done |= np.isin(self.image_ids, store.image_ids)
        for _, head in self._chunks():
            done[head["rows"]] = True
        return np.flatnonzero(~done).astype(np.int64)

    def up_to_date(self) -> bool:
        """Published, for exactly this table, with no chunk waiting to be published."""
        pending = self.chunks_dir.is_dir() and any(self.chunks_dir.glob("*.npz"))
        store = None if pending else self._published()
        if store is None:
            return False
        with store:
            return np.array_equal(store.image_ids, self.image_ids)

    @staticmethod
    def chunks(rows: Sequence[int] | np.ndarray, size: int) -> list[list[int]]:
        """``rows`` in order, cut into runs of at most ``size``."""
        r = [int(x) for x in rows]
        return [r[i : i + size] for i in range(0, len(r), max(1, int(size)))]

    # -- publish -----------------------------------------------------------------------
    def publish(self) -> dict[str, Any]:
        """Write every row (chunks first, else the published layout) as a new generation.

        Raises :class:`FeatureFileError` naming the rows still missing. Returns the
        new ``layout.json`` content.
        """
        old = self._published()
        try:
            return _Publisher(self, old).run()
        finally:
            if old is not None:
                old.close()


class _Publisher:
    """One publish: plan every row's source, write the records, switch layout.json."""

    def __init__(self, writer: FeatureStoreWriter, old: FeatureStore | None) -> None:
        self.w, self.old = writer, old
        n = len(writer.image_ids)
        self.source = np.full(n, -1, np.int64)  # chunk number, or -2: the old layout
        self.count = np.zeros(n, np.int64)
        self.chunks: list[tuple[Path, IntArray]] = []
        self.dim: int | None = None

    def plan(self) -> None:
        for path, head in self.w._chunks():
            rows = head["rows"]
            fresh = self.source[rows] == -1
            if fresh.any():
                self.source[rows[fresh]] = len(self.chunks)
                self.count[rows[fresh]] = head["count"][fresh]
                self.chunks.append((path, rows))
                self.dim = self.dim or int(head["dim"])
        if self.old is not None:
            index = {str(i): r for r, i in enumerate(self.old.image_ids)}
            for r in np.flatnonzero(self.source == -1):
                j = index.get(str(self.w.image_ids[r]))
                if j is not None:
                    self.source[r], self.count[r] = -2, self.old.counts[j]
            self.dim = self.dim or self.old.dim
        missing = np.flatnonzero(self.source == -1)
        if len(missing):
            ids = self.w.image_ids[missing[:5]].tolist()
            raise FeatureFileError(
                f"{self.w.directory}: cannot publish, {len(missing)} images have no features "
                f"yet (e.g. {ids})"
            )

    def run(self) -> dict[str, Any]:
        self.plan()
        w, dim = self.w, int(self.dim or 0)
        offsets, total = _offsets(_record_bytes(self.count, dim, w.dtype.itemsize))
        gen = f"{time.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(3)}"
        data, table = w.directory / f"{gen}.bin", w.directory / f"{gen}.npz"
        partial = data.with_suffix(".bin.partial")
        sizes = np.zeros((len(self.count), 2), np.int64)
        with partial.open("wb") as fh:
            fh.truncate(total)
            for k, (path, rows) in enumerate(self.chunks):
                self._copy_chunk(fh.fileno(), path, rows, k, offsets, sizes)
            self._copy_old(fh.fileno(), offsets, sizes)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(partial, data)
        arrays = {
            "image_id": w.image_ids,
            "offset": offsets,
            "count": self.count,
            "image_size": sizes,
        }
        atomic_write(table, lambda fh: np.savez(fh, **cast(dict[str, Any], arrays)))
        meta = {
            "format": LAYOUT_FORMAT, "format_version": LAYOUT_FORMAT_VERSION,
            "preset": w.preset, "descriptor_dtype": w.dtype.name, "dim": dim,
            "n_images": len(self.count), "n_keypoints": int(self.count.sum()),
            "data": data.name, "table": table.name, "data_bytes": total,
            "record": "keypoints (n,2) float32 | descriptors (n,dim) | scores (n,) float16, "
                      f"each record at a {ALIGN}-byte boundary",
            "published_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }  # fmt: skip
        atomic_write_json(w.directory / LAYOUT_FILE, meta)
        self._clean(keep={data.name, table.name})
        return meta

    def _copy_chunk(self, fd: int, path: Path, rows: IntArray, k: int, offsets: IntArray,
                    sizes: IntArray) -> None:  # fmt: skip
        with np.load(path, allow_pickle=False) as z:
            c = {
                name: z[name]
                for name in ("count", "image_size", "keypoints", "descriptors", "scores")
            }
        starts = np.concatenate([[0], np.cumsum(c["count"])])
        for i, r in enumerate(rows):
            if self.source[r] != k:
                continue  # an earlier chunk covers this row
            a, b = int(starts[i]), int(starts[i + 1])
            _write_record(fd, int(offsets[r]), c["keypoints"][a:b], c["descriptors"][a:b],
                          c["scores"][a:b], self.w.dtype)  # fmt: skip
            sizes[r] = c["image_size"][i]

    def _copy_old(self, fd: int, offsets: IntArray, sizes: IntArray) -> None:
        if self.old is None:
            return
        for r in np.flatnonzero(self.source == -2):
            f = self.old.read(self.old.row_of(str(self.w.image_ids[r])))
            _write_record(fd, int(offsets[r]), f.keypoints, f.descriptors, f.scores, self.w.dtype)
            sizes[r] = f.image_size

    def _clean(self, keep: set[str]) -> None:
        for p in self.w.directory.iterdir():
            if p.is_file() and p.name != LAYOUT_FILE and p.name not in keep:
                p.unlink(missing_ok=True)  # an open reader keeps its file until it closes
        for path, _ in self.chunks:
            path.unlink(missing_ok=True)
        if self.w.chunks_dir.is_dir() and not any(self.w.chunks_dir.iterdir()):
            self.w.chunks_dir.rmdir()


def _write_record(
    fd: int, offset: int, kp: np.ndarray, desc: np.ndarray, scores: np.ndarray, dtype: np.dtype
) -> None:
    parts = [np.ascontiguousarray(kp, np.float32), np.ascontiguousarray(desc, dtype),
             np.ascontiguousarray(scores, np.float16)]  # fmt: skip
    views = [p.data.cast("B") for p in parts if p.size]
    if views:
        os.pwritev(fd, views, offset)
