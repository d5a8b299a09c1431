"""VLAD global descriptors over local descriptors, learned from the map itself.

No downloaded weights: the vocabulary is k-means on the map's own local descriptors
(``faiss.Kmeans``, seeded) and the projection is a PCA of the map's VLADs (optionally
whitened).

For local descriptors x_j (N, D) and centroids c_i (k, D), with hard assignment
a(j) = argmin_i |x_j - c_i|,

    v_i = sum_{j: a(j) = i} (x_j - c_i)          residual sum, (k, D)
    v_i <- v_i / |v_i|                           intra-normalisation (per cluster)
    v   <- sign(v) sqrt(|v|)                     signed square root (power law)
    v   <- v / |v|                               global L2
    g   =  normalise(W (v - mu))                 PCA to d dims (W optionally whitened), L2

Intra-normalisation stops bursty clusters (foliage, fences) from dominating; the
signed square root damps large components. PCA to 512-d keeps the stored descriptor
at 2 KB (fp32). Whitening is off by default: on Gardens Point (240 training images)
whitening with a 1 % eigenvalue floor lowered top-1-after-verification by 2.5-6
points, and with the floor at the mean eigenvalue by 0-2 points, against plain PCA:
most of the few hundred eigen-directions a small map can estimate are noise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import faiss
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
VOCABULARY_FORMAT = "credloc-vlad-vocabulary"
VOCABULARY_FORMAT_VERSION = 1


class VocabularyError(ValueError):
    """A vocabulary that is malformed, too new, or does not fit the features."""


def learn_centroids(
    descriptors: F32, k: int = 64, seed: int = 0, niter: int = 25, max_points: int = 200_000
) -> F32:
    """k-means centroids (k, D) of local descriptors (N, D), deterministic given ``seed``."""
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if x.ndim != 2 or x.shape[0] < k:
        raise VocabularyError(f"need at least k={k} descriptors (N, D) to learn, got {x.shape}")
    if x.shape[0] > max_points:
        x = x[np.random.default_rng(seed).choice(x.shape[0], max_points, replace=False)]
    km = faiss.Kmeans(x.shape[1], k, niter=niter, seed=seed, verbose=False,
                      max_points_per_centroid=max(1, max_points // k))  # fmt: skip
    km.train(x)
    return np.asarray(km.centroids, dtype=np.float32).reshape(k, x.shape[1])


def assign(descriptors: F32, centroids: F32) -> npt.NDArray[np.int64]:
    """Hard assignment (N,): index of the nearest centroid in L2."""
    # argmin |x - c|^2 = argmax (x.c - |c|^2 / 2); |x|^2 is common to every centroid
    scores = descriptors @ centroids.T - 0.5 * np.einsum("kd,kd->k", centroids, centroids)
    return np.argmax(scores, axis=1)


def vlad_residuals(descriptors: F32, centroids: F32) -> F32:
    """Un-normalised VLAD: per-cluster residual sums (k, D)."""
    x = np.asarray(descriptors, dtype=np.float32)
    k, d = centroids.shape
    v = np.zeros((k, d), np.float32)
    if x.shape[0] == 0:
        return v
    a = assign(x, centroids)
    np.add.at(v, a, x)
    counts = np.bincount(a, minlength=k).astype(np.float32)
    return v - counts[:, None] * centroids


def intra_normalize(v: F32, eps: float = 1e-12) -> F32:
    """Unit L2 norm per cluster row of (k, D); empty clusters stay zero."""
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    return np.where(norms > eps, v / np.maximum(norms, eps), 0.0).astype(np.float32)


def signed_sqrt(v: F32) -> F32:
    return (np.sign(v) * np.sqrt(np.abs(v))).astype(np.float32)


def l2_normalize(v: F32, eps: float = 1e-12) -> F32:
    """Unit L2 norm along the last axis; an all-zero vector stays zero."""
    norms = np.linalg.norm(v, axis=-1, keepdims=True)
    return (v / np.maximum(norms, eps)).astype(np.float32)


def vlad(descriptors: F32, centroids: F32) -> F32:
    """Normalised VLAD (k * D,): residuals, intra-norm, signed sqrt, global L2."""
    v = signed_sqrt(intra_normalize(vlad_residuals(descriptors, centroids)))
    return l2_normalize(v.reshape(-1))


def learn_pca(
    vlads: F32, dim: int = 512, whiten: bool = False, eig_floor: float = 1.0
) -> tuple[F32, F32]:
    """PCA projection (optionally whitening) of VLADs (n, k*D).

    Returns ``mean`` (k*D,) and ``proj`` (d, k*D) with d = min(dim, n - 1, k*D) so
    that ``proj @ (v - mean)`` is the projected descriptor. With ``whiten``, row i
    is divided by sqrt(lambda_i + floor), floor = ``eig_floor`` x the mean kept
    eigenvalue: a pure 1/sqrt(lambda) blows up the smallest components, which on a
    few hundred training images are mostly noise.
    """
    x = np.asarray(vlads, dtype=np.float64)
    n, full = x.shape
    d = int(min(dim, n - 1, full))
    if d < 1:
        raise VocabularyError(f"need at least 2 images to learn PCA, got {n}")
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    lam = (s[:d] ** 2) / max(n - 1, 1)
    proj = vt[:d]
    if whiten:
        proj = proj / np.sqrt(lam + eig_floor * lam.mean())[:, None]
    return mean.astype(np.float32), proj.astype(np.float32)


@dataclass(frozen=True)
class VladVocabulary:
    """A fitted VLAD vocabulary: centroids (k, D) and optional PCA (d, k*D).

    ``meta`` records how it was learned (preset, seed, training sizes).
    """

    centroids: F32
    pca_mean: F32 | None = None
    pca_proj: F32 | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c = np.ascontiguousarray(self.centroids, dtype=np.float32)
        if c.ndim != 2 or c.shape[0] < 1:
            raise VocabularyError(f"centroids must be (k, D), got {c.shape}")
        object.__setattr__(self, "centroids", c)
        if (self.pca_mean is None) != (self.pca_proj is None):
            raise VocabularyError("pca_mean and pca_proj must be given together")
        if self.pca_proj is not None and self.pca_mean is not None:
            full = c.shape[0] * c.shape[1]
            mean = np.asarray(self.pca_mean, np.float32).reshape(-1)
            proj = np.ascontiguousarray(self.pca_proj, dtype=np.float32)
            if mean.shape != (full,) or proj.ndim != 2 or proj.shape[1] != full:
                raise VocabularyError(
                    f"PCA must be mean ({full},) and proj (d, {full}); "
                    f"got {mean.shape} and {proj.shape}"
                )
            object.__setattr__(self, "pca_mean", mean)
            object.__setattr__(self, "pca_proj", proj)

    @property
    def k(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def descriptor_dim(self) -> int:
        return int(self.centroids.shape[1])

    @property
    def dim(self) -> int:
        """Dimension of the global descriptor this vocabulary produces."""
        if self.pca_proj is None:
            return self.k * self.descriptor_dim
        return int(self.pca_proj.shape[0])

    def raw(self, descriptors: npt.NDArray[np.floating]) -> F32:
        """Normalised VLAD before PCA, (k * D,)."""
        x = np.asarray(descriptors, dtype=np.float32)
        if x.ndim != 2 or (x.shape[0] and x.shape[1] != self.descriptor_dim):
            raise VocabularyError(
                f"descriptors must be (N, {self.descriptor_dim}) for this vocabulary, got {x.shape}"
            )
        return vlad(x.reshape(-1, self.descriptor_dim), self.centroids)

    def project(self, raw: F32) -> F32:
        """PCA-project and L2-normalise raw VLADs (..., k*D) -> (..., dim)."""
        if self.pca_proj is None or self.pca_mean is None:
            return l2_normalize(np.asarray(raw, np.float32))
        # float32 @ float32 is float32 at runtime; numpy's matmul stub says float64
        projected = cast(F32, (np.asarray(raw, np.float32) - self.pca_mean) @ self.pca_proj.T)
        return l2_normalize(projected)

    def encode(self, descriptors: npt.NDArray[np.floating]) -> F32:
        """Global descriptor (dim,) float32, unit L2 (zero for an image without keypoints)."""
        return self.project(self.raw(descriptors))

    # -- persistence ----------------------------------------------------------------
    def to_dict(self) -> tuple[dict[str, Any], dict[str, F32]]:
        """JSON-able metadata and the arrays to store beside it (npz)."""
        meta = {
            "format": VOCABULARY_FORMAT,
            "format_version": VOCABULARY_FORMAT_VERSION,
            "k": self.k,
            "descriptor_dim": self.descriptor_dim,
            "dim": self.dim,
            "pca": self.pca_proj is not None,
            **{key: val for key, val in self.meta.items() if key not in _RESERVED},
        }
        arrays = {"centroids": self.centroids}
        if self.pca_proj is not None and self.pca_mean is not None:
            arrays |= {"pca_mean": self.pca_mean, "pca_proj": self.pca_proj}
        return meta, arrays

    @classmethod
    def from_dict(
        cls, meta: Mapping[str, Any], arrays: Mapping[str, F32], where: str = "vocabulary"
    ) -> VladVocabulary:
        """Inverse of :meth:`to_dict`; raises :class:`VocabularyError` with ``where``."""
        if meta.get("format") != VOCABULARY_FORMAT:
            raise VocabularyError(f"{where}: not a credloc VLAD vocabulary")
        version = meta.get("format_version")
        if not isinstance(version, int) or version > VOCABULARY_FORMAT_VERSION:
            raise VocabularyError(
                f"{where}: vocabulary format {version!r} is not supported (this credloc "
                f"reads up to {VOCABULARY_FORMAT_VERSION}); rebuild with `credloc build-map`"
            )
        if "centroids" not in arrays:
            raise VocabularyError(f"{where}: centroids array missing")
        pca = bool(meta.get("pca"))
        try:
            vocab = cls(
                arrays["centroids"],
                arrays["pca_mean"] if pca else None,
                arrays["pca_proj"] if pca else None,
                meta={key: val for key, val in meta.items() if key not in _RESERVED},
            )
        except KeyError as exc:
            raise VocabularyError(f"{where}: PCA array {exc} missing") from exc
        if vocab.k != meta.get("k") or vocab.dim != meta.get("dim"):
            raise VocabularyError(f"{where}: arrays do not match k/dim in the metadata")
        return vocab


_RESERVED = ("format", "format_version", "k", "descriptor_dim", "dim", "pca")


def fit_vocabulary(
    descriptor_sets: Sequence[npt.NDArray[np.floating]],
    k: int = 64,
    pca_dim: int | None = 512,
    whiten: bool = False,
    seed: int = 0,
    max_points: int = 200_000,
    max_pca_images: int = 20_000,
    meta: Mapping[str, Any] | None = None,
) -> VladVocabulary:
    """Learn centroids and PCA from the local descriptors of the map's images.

    Parameters
    ----------
    descriptor_sets
        One (N_i, D) array per training image.
    k, seed, max_points
        k-means size, seed, and the subsample size of the descriptor pool.
    pca_dim, whiten
        PCA output dimension (None: no PCA) and whether to whiten.
    max_pca_images
        Subsample of images for the PCA (the SVD is O(n * (k*D)^2) at most).
    """
    rng = np.random.default_rng(seed)
    per_image = max(1, max_points // max(1, len(descriptor_sets)))
    pool = [_subsample(np.asarray(d, np.float32), per_image, rng) for d in descriptor_sets]
    centroids = learn_centroids(np.concatenate(pool), k=k, seed=seed, max_points=max_points)
    info = {"seed": seed, "n_train_images": len(descriptor_sets),
            "n_train_descriptors": int(sum(len(p) for p in pool)), **(meta or {})}  # fmt: skip
    if pca_dim is None:
        return VladVocabulary(centroids, meta=info)
    order = rng.permutation(len(descriptor_sets))[:max_pca_images]
    raws = np.stack([vlad(np.asarray(descriptor_sets[i], np.float32), centroids) for i in order])
    mean, proj = learn_pca(raws, dim=pca_dim, whiten=whiten)
    info |= {"whiten": whiten, "n_pca_images": len(order)}
    return VladVocabulary(centroids, mean, proj, meta=info)


def _subsample(x: F32, n: int, rng: np.random.Generator) -> F32:
    return x if len(x) <= n else x[rng.choice(len(x), n, replace=False)]
