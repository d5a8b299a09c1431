"""hloc's ``features.h5``: the exchange format, converted in and exported on demand.

One HDF5 group per image id with datasets ``keypoints`` (N, 2) float32,
``descriptors`` (N, D) float16, ``scores`` (N,) float16 and ``image_size`` (2,) int
(width, height of the working image); file attributes name the preset and the format
version (1). Bundles built before the serving layout (:mod:`app.storage.features`)
hold their features this way; :func:`import_hloc` moves them into a
:class:`FeatureStoreWriter` without extracting anything, :func:`export_hloc` writes
a published layout back out (``credloc export-features``) for hloc and other tools.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import h5py
import numpy as np

from app.domain.features.base import LocalFeatureSet
from app.storage.feature_writer import FeatureStoreWriter
from app.storage.features import FeatureFileError, FeatureStore

HLOC_FORMAT_VERSION = 1
_DATASETS = ("keypoints", "descriptors", "scores", "image_size")


def _open(path: Path, mode: str = "r") -> h5py.File:
    try:
        return h5py.File(path, mode)
    except (OSError, ValueError) as exc:
        raise FeatureFileError(f"{path}: cannot open features file ({exc})") from exc


def _check_attrs(f: h5py.File, path: Path, preset: str | None) -> None:
    version = int(f.attrs.get("format_version", 0))
    if version > HLOC_FORMAT_VERSION:
        raise FeatureFileError(
            f"{path}: features format {version} is newer than supported "
            f"({HLOC_FORMAT_VERSION}); upgrade credloc or rebuild the map"
        )
    found = f.attrs.get("preset")
    if preset is not None and found is not None and str(found) != preset:
        raise FeatureFileError(
            f"{path}: features were extracted with preset {found!r}, not {preset!r}; "
            "rebuild the map with one preset"
        )


def _is_complete(group: h5py.Group) -> bool:
    return all(name in group for name in _DATASETS)


def list_image_ids(path: str | Path) -> list[str]:
    """Ids of the complete image groups in a features file (nested ids use '/')."""
    ids: list[str] = []
    with _open(Path(path)) as f:

        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Group) and _is_complete(obj):
                ids.append(name)

        f.visititems(visit)
    return ids


def _read_group(group: h5py.Group) -> LocalFeatureSet:
    return LocalFeatureSet(
        group["keypoints"][()],
        group["descriptors"][()],
        group["scores"][()].astype(np.float32),
        group["image_size"][()],
    )


def iter_hloc(
    path: str | Path, image_ids: Iterable[str], preset: str | None = None
) -> Iterator[tuple[str, LocalFeatureSet]]:
    """Stream (image_id, features) for the ids given, one open file for all."""
    path = Path(path)
    with _open(path) as f:
        _check_attrs(f, path, preset)
        for image_id in image_ids:
            if image_id not in f or not _is_complete(f[image_id]):
                raise FeatureFileError(f"{path}: no features for image {image_id!r}")
            yield image_id, _read_group(f[image_id])


def file_preset(path: str | Path) -> str | None:
    """The preset a features file was written with (None for foreign hloc files)."""
    with _open(Path(path)) as f:
        found = f.attrs.get("preset")
        return None if found is None else str(found)


def write_hloc(
    path: str | Path, preset: str | None, items: Iterable[tuple[str, LocalFeatureSet]]
) -> int:
    """Write a features.h5 (through ``<path>.partial`` and a rename); returns images written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    n = 0
    try:
        with h5py.File(tmp, "w") as f:
            if preset is not None:
                f.attrs["preset"] = preset
            f.attrs["format_version"] = HLOC_FORMAT_VERSION
            for image_id, feats in items:
                g = f.create_group(image_id)
                g.create_dataset("keypoints", data=feats.keypoints.astype(np.float32))
                g.create_dataset("descriptors", data=feats.descriptors)
                g.create_dataset("scores", data=feats.scores.astype(np.float16))
                g.create_dataset("image_size", data=feats.image_size.astype(np.int32))
                n += 1
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return n


def export_hloc(store: FeatureStore, path: str | Path) -> int:
    """A published layout as features.h5, every image in table order; returns the count."""
    return write_hloc(path, store.preset, store.iter())


def import_hloc(path: str | Path, writer: FeatureStoreWriter, chunk: int = 256) -> int:
    """Copy the images of ``writer``'s table that ``path`` holds into chunks.

    Rows already published or chunked are skipped, and so are ids the file lacks
    (the build extracts those). Descriptors keep their stored values, so matching on
    the converted layout gives the same n_kpm. Returns the number of images copied.
    """
    path = Path(path)
    have = set(list_image_ids(path))
    rows = [int(r) for r in writer.todo_rows() if str(writer.image_ids[r]) in have]
    copied = 0
    for part in writer.chunks(rows, chunk):
        key = writer.chunk_key(part)
        if writer.has_chunk(key):
            continue
        ids = [str(writer.image_ids[r]) for r in part]
        feats = [f for _, f in iter_hloc(path, ids, preset=writer.preset)]
        writer.write_chunk(part, feats, key)
        copied += len(part)
    return copied
