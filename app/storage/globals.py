"""Global descriptors, FAISS indexes and the VLAD vocabulary on disk.

``traversals/<name>/global.npy``    (N, d) float32 unit global descriptors, table order
``traversals/<name>/index.faiss``   FAISS index over global.npy
``vocabulary/vocabulary.json``      format, version, sizes, how it was learned, checksum
``vocabulary/vocabulary.npz``       centroids (k, D), pca_mean (k*D,), pca_proj (d, k*D)

The JSON is written last, after the arrays, so a reader that finds it finds the npz
it names; its sha256 catches an npz from another build.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from app.domain.features.vlad import VladVocabulary, VocabularyError
from app.domain.retrieval.faiss_index import FaissTraversalIndex
from app.storage.atomic import atomic_write, atomic_write_json

VOCABULARY_JSON = "vocabulary.json"
VOCABULARY_NPZ = "vocabulary.npz"


def save_global_descriptors(path: str | Path, descriptors: npt.NDArray[np.floating]) -> None:
    arr = np.ascontiguousarray(descriptors, dtype=np.float32)
    if arr.ndim != 2:
        raise ValueError(f"global descriptors must be (N, d), got {arr.shape}")
    atomic_write(Path(path), lambda fh: np.save(fh, arr, allow_pickle=False))


def load_global_descriptors(path: str | Path, mmap: bool = False) -> npt.NDArray[np.float32]:
    try:
        arr = np.load(Path(path), mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable global descriptors ({exc})") from exc
    if arr.ndim != 2 or arr.dtype != np.float32:
        raise ValueError(f"{path}: expected (N, d) float32, got {arr.shape} {arr.dtype}")
    return arr


def save_index(path: str | Path, index: FaissTraversalIndex) -> None:
    index.save(path)


def load_index(path: str | Path) -> FaissTraversalIndex:
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: FAISS index missing; run `credloc build-map`")
    return FaissTraversalIndex.load(path)


def save_vocabulary(directory: str | Path, vocab: VladVocabulary) -> Path:
    """Write the npz, then the JSON naming it (with its sha256). Returns the JSON path."""
    directory = Path(directory)
    meta, arrays = vocab.to_dict()
    npz = directory / VOCABULARY_NPZ
    # as dict[str, Any]: mypy otherwise matches **arrays against savez's `allow_pickle: bool`
    atomic_write(npz, lambda fh: np.savez(fh, **cast(dict[str, Any], arrays)))
    meta = {**meta, "arrays": VOCABULARY_NPZ, "sha256": _sha256(npz)}
    atomic_write_json(directory / VOCABULARY_JSON, meta)
    return directory / VOCABULARY_JSON


def load_vocabulary(directory: str | Path) -> VladVocabulary:
    """Read and check a vocabulary; :class:`VocabularyError` names the file at fault."""
    directory = Path(directory)
    jpath = directory / VOCABULARY_JSON
    try:
        meta = json.loads(jpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise VocabularyError(f"{jpath}: vocabulary missing; run `credloc build-map`") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise VocabularyError(f"{jpath}: unreadable vocabulary ({exc})") from exc
    if not isinstance(meta, dict):
        raise VocabularyError(f"{jpath}: not a vocabulary object")
    npz = directory / str(meta.get("arrays", VOCABULARY_NPZ))
    if not npz.is_file():
        raise VocabularyError(f"{npz}: vocabulary arrays missing")
    if meta.get("sha256") and meta["sha256"] != _sha256(npz):
        raise VocabularyError(f"{npz}: checksum does not match {jpath}; rebuild the map")
    with np.load(npz, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    meta = {k: v for k, v in meta.items() if k not in ("arrays", "sha256")}
    return VladVocabulary.from_dict(meta, arrays, where=str(jpath))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class RawVladCache:
    """Un-projected VLADs of one traversal, kept between build stages.

    ``traversals/<name>/vlad_raw.h5`` holds ``raw`` (N, k*D) float16 in table order,
    ``done`` (N,) uint8, and the id of the centroids they were computed with. Dense
    VLAD needs the image (a forward pass), so the build computes it in the same pass
    that extracts the local features and caches it here for the PCA that follows;
    a cache from other centroids (or another table size) is reset on open.
    """

    FILE = "vlad_raw.h5"

    def __init__(self, path: str | Path, n_images: int, dim: int, vocabulary_id: str) -> None:
        import h5py  # local: only the build needs it

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = h5py.File(self.path, "a")
        except OSError:
            self.path.unlink(missing_ok=True)  # broken by a kill mid-write: start over
            self._file = h5py.File(self.path, "a")
        f = self._file
        stale = (
            f.attrs.get("vocabulary_id") != vocabulary_id
            or "raw" not in f
            or f["raw"].shape != (n_images, dim)
        )
        if stale:
            for name in ("raw", "done"):
                if name in f:
                    del f[name]
            f.create_dataset("raw", (n_images, dim), np.float16, chunks=(1, dim))
            f.create_dataset("done", (n_images,), np.uint8, fillvalue=0)
            f.attrs["vocabulary_id"] = vocabulary_id

    def done(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self._file["done"][()], dtype=bool)

    def write(self, row: int, raw: npt.NDArray[np.floating]) -> None:
        self._file["raw"][row] = np.asarray(raw, np.float16)
        self._file["done"][row] = 1

    def read(self, rows: npt.NDArray[np.int64] | None = None) -> npt.NDArray[np.float32]:
        """Raw VLADs (len(rows), k*D) float32; every row asked for must be done."""
        done = self.done()
        rows = np.arange(len(done)) if rows is None else np.asarray(rows)
        if not done[rows].all():
            raise ValueError(
                f"{self.path}: raw VLADs missing for {int((~done[rows]).sum())} images"
            )
        return np.asarray(self._file["raw"][()][rows], dtype=np.float32)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> RawVladCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def vocabulary_id(centroids: npt.NDArray[np.floating]) -> str:
    """Stable id of a set of centroids (sha256 of their float32 bytes, 16 hex digits)."""
    return hashlib.sha256(np.ascontiguousarray(centroids, np.float32).tobytes()).hexdigest()[:16]


def vocabulary_checksum(directory: str | Path) -> str | None:
    """The sha256 the vocabulary's JSON records for its arrays (None: no vocabulary yet).

    It changes exactly when the centroids or the PCA do, so what was computed with a
    vocabulary (global descriptors, cross-validation records) can be keyed by it.
    """
    try:
        meta = json.loads((Path(directory) / VOCABULARY_JSON).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return str(meta["sha256"]) if isinstance(meta, dict) and meta.get("sha256") else None
