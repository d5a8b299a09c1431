"""Local features on disk in hloc's layout: one HDF5 group per image.

``features.h5`` of a traversal holds, per image id, a group with datasets
``keypoints`` (N, 2) float32, ``descriptors`` (N, D) float16, ``scores`` (N,)
float16 and ``image_size`` (2,) int (width, height of the working image; keypoints
are in its pixels). The file's attributes name the feature preset and this module's
format version, so a file written with another preset is never mixed in silently.

Writes are resumable: :class:`FeatureFileWriter` appends to ``features.h5.partial``,
flushing as it goes, and renames it to ``features.h5`` only when the traversal is
complete; a rerun reopens the partial file and skips the images already in it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import h5py
import numpy as np
import numpy.typing as npt

from app.domain.features.base import LocalFeatureSet

FEATURES_FORMAT_VERSION = 1
_DATASETS = ("keypoints", "descriptors", "scores", "image_size")


class FeatureFileError(Exception):
    """A features file that is missing, unreadable, from another preset or too new."""


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def _check_attrs(f: h5py.File, path: Path, preset: str | None) -> None:
    version = int(f.attrs.get("format_version", 0))
    if version > FEATURES_FORMAT_VERSION:
        raise FeatureFileError(
            f"{path}: features format {version} is newer than supported "
            f"({FEATURES_FORMAT_VERSION}); upgrade credloc or rebuild the map"
        )
    found = f.attrs.get("preset")
    if preset is not None and found is not None and str(found) != preset:
        raise FeatureFileError(
            f"{path}: features were extracted with preset {found!r}, not {preset!r}; "
            "rebuild the map with one preset"
        )


def _open(path: Path, mode: str = "r") -> h5py.File:
    try:
        return h5py.File(path, mode)
    except (OSError, ValueError) as exc:
        raise FeatureFileError(f"{path}: cannot open features file ({exc})") from exc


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


def read_group(group: h5py.Group) -> LocalFeatureSet:
    """One image's features from its open HDF5 group."""
    return LocalFeatureSet(
        group["keypoints"][()],
        group["descriptors"][()],
        group["scores"][()].astype(np.float32),
        group["image_size"][()],
    )


def read_features(path: str | Path, image_id: str) -> LocalFeatureSet:
    """One image's features (descriptors in their stored dtype)."""
    with _open(Path(path)) as f:
        if image_id not in f or not _is_complete(f[image_id]):
            raise FeatureFileError(f"{path}: no features for image {image_id!r}")
        return read_group(f[image_id])


def write_group(f: h5py.File, image_id: str, feats: LocalFeatureSet, dtype: np.dtype) -> None:
    """Write (or replace) one image's group."""
    if image_id in f:
        del f[image_id]
    g = f.create_group(image_id)
    g.create_dataset("keypoints", data=feats.keypoints.astype(np.float32))
    g.create_dataset("descriptors", data=feats.descriptors.astype(dtype))
    # scores only rank keypoints: half precision is plenty and saves 2 bytes/keypoint
    g.create_dataset("scores", data=feats.scores.astype(np.float16))
    g.create_dataset("image_size", data=feats.image_size.astype(np.int32))


class FeatureFileWriter:
    """Resumable writer of one traversal's ``features.h5`` (a context manager).

    Parameters
    ----------
    path
        Final path (``traversals/<name>/features.h5``).
    preset
        Feature preset name, stored as a file attribute and checked on resume.
    dtype
        Descriptor dtype on disk.
    flush_every
        Images between flushes: what a killed build loses at most.
    """

    def __init__(self, path: Path, preset: str, dtype: np.dtype, flush_every: int = 32) -> None:
        self.path = Path(path)
        self.preset = preset
        self.dtype = np.dtype(dtype)
        self.flush_every = flush_every
        self._file: h5py.File | None = None
        self._pending = 0

    def __enter__(self) -> FeatureFileWriter:
        tmp = partial_path(self.path)
        if self.path.exists() and not tmp.exists():
            os.replace(self.path, tmp)  # adding images to a finished file: reopen it
        try:
            self._file = h5py.File(tmp, "a", libver="latest")
        except OSError:
            tmp.unlink(missing_ok=True)  # a partial file broken by a kill: start over
            self._file = h5py.File(tmp, "a", libver="latest")
        _check_attrs(self._file, tmp, self.preset)
        self._file.attrs["preset"] = self.preset
        self._file.attrs["format_version"] = FEATURES_FORMAT_VERSION
        return self

    @property
    def file(self) -> h5py.File:
        if self._file is None:
            raise RuntimeError("FeatureFileWriter used outside its with-block")
        return self._file

    def done_ids(self) -> set[str]:
        """Image ids already written completely."""
        done: set[str] = set()

        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Group) and _is_complete(obj):
                done.add(name)

        self.file.visititems(visit)
        return done

    def write(self, image_id: str, feats: LocalFeatureSet) -> None:
        write_group(self.file, image_id, feats, self.dtype)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.file.flush()
            self._pending = 0

    def commit(self) -> None:
        """Close and publish the finished file under its final name."""
        self.file.close()
        self._file = None
        os.replace(partial_path(self.path), self.path)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._file is not None:
            self._file.close()  # leaves the partial file for the next run to resume
            self._file = None


@dataclass(frozen=True, slots=True)
class PaddedFeatures:
    """Features of many images padded to one keypoint count, for batched matching.

    Attributes
    ----------
    keypoints : (N, K, 2) float32
    descriptors : (N, K, D) in the stored dtype; padded rows are zero
    counts : (N,) int64, valid keypoints per image
    image_sizes : (N, 2) int64, (width, height)
    """

    keypoints: npt.NDArray[np.float32]
    descriptors: npt.NDArray[np.floating]
    counts: npt.NDArray[np.int64]
    image_sizes: npt.NDArray[np.int64]


def load_padded(
    path: str | Path, image_ids: Sequence[str], max_keypoints: int, preset: str | None = None
) -> PaddedFeatures:
    """Read the features of ``image_ids`` (in that order) into padded arrays.

    Images with more than ``max_keypoints`` keep their best ``max_keypoints``.
    Raises :class:`FeatureFileError` when an id is missing.
    """
    path = Path(path)
    with _open(path) as f:
        _check_attrs(f, path, preset)
        n, k = len(image_ids), int(max_keypoints)
        dim = _descriptor_dim(f, path, image_ids)
        dtype = f[image_ids[0]]["descriptors"].dtype if n else np.dtype(np.float16)
        kps = np.zeros((n, k, 2), np.float32)
        desc = np.zeros((n, k, dim), dtype)
        counts = np.zeros(n, np.int64)
        sizes = np.zeros((n, 2), np.int64)
        for i, image_id in enumerate(image_ids):
            g = f.get(image_id)
            if g is None or not _is_complete(g):
                raise FeatureFileError(f"{path}: no features for image {image_id!r}")
            m = min(k, g["keypoints"].shape[0])
            kps[i, :m] = g["keypoints"][:m]
            desc[i, :m] = g["descriptors"][:m]
            counts[i] = m
            sizes[i] = g["image_size"][()]
    return PaddedFeatures(kps, desc, counts, sizes)


def _descriptor_dim(f: h5py.File, path: Path, image_ids: Sequence[str]) -> int:
    for image_id in image_ids[:1]:
        if image_id not in f:
            raise FeatureFileError(f"{path}: no features for image {image_id!r}")
        return int(f[image_id]["descriptors"].shape[1])
    return 0


def iter_features(
    path: str | Path, image_ids: Iterable[str]
) -> Iterable[tuple[str, LocalFeatureSet]]:
    """Stream (image_id, features) for the ids given, one open file for all."""
    path = Path(path)
    with _open(path) as f:
        for image_id in image_ids:
            if image_id not in f or not _is_complete(f[image_id]):
                raise FeatureFileError(f"{path}: no features for image {image_id!r}")
            yield image_id, read_group(f[image_id])


def file_preset(path: str | Path) -> str | None:
    """The preset a features file was written with (None for foreign hloc files)."""
    with _open(Path(path)) as f:
        found = f.attrs.get("preset")
        return None if found is None else str(found)
