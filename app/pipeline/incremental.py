"""Builds that keep the map's vocabulary (``build-map --keep-vocabulary``, add-traversal).

A traversal's global descriptors depend only on its own images and the vocabulary
(VLAD centroids + PCA). Keeping the vocabulary therefore leaves every built
traversal's descriptors, index and cross-validation records valid: only traversals
without descriptors from this vocabulary are extracted and indexed. The index stage
records, per traversal, the vocabulary checksum and image-table fingerprint its
descriptors were made from (``stages.index.traversals``), so "built with this
vocabulary" is a lookup, not a guess.

Whether the kept vocabulary still fits is measured, not assumed
(:func:`vocabulary_fit`): the share of a traversal's centred VLAD energy its PCA
basis keeps, against the same share on the traversals the vocabulary was learned
from. A traversal whose scenes the vocabulary never saw (a new condition, a new
area) keeps visibly less; below :data:`RELEARN_RATIO` of the learned traversals'
share the build warns that the vocabulary should be relearned (a full ``build-map``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.features.vlad import VladVocabulary
from app.domain.retrieval.faiss_index import build_index
from app.pipeline.mapbuild import (
    IndexSettings,
    _Build,
    _bytes_per_image,
    _now,
    _raw_vlads,
    _record_features,
    _sample_rows,
    extract_features,
)
from app.storage.bundle import BundleIncomplete, MapBundle
from app.storage.globals import (
    load_vocabulary,
    save_global_descriptors,
    save_index,
    vocabulary_checksum,
)

log = logging.getLogger("credloc.mapbuild")

#: warn when a new traversal's retained VLAD energy is below this share of the learned
#: traversals' (docs/service.md, "Adding a traversal", has the measurement behind it)
RELEARN_RATIO = 0.85
FIT_SAMPLE = 300  # images per side of the comparison


def kept_vocabulary(bundle: MapBundle) -> VladVocabulary:
    """The bundle's complete vocabulary (centroids and PCA), or a clear error."""
    if not (bundle.vocabulary_dir / "vocabulary.json").is_file():
        raise BundleIncomplete(
            f"{bundle.root}: no vocabulary to keep; run `credloc build-map` first"
        )
    vocab = load_vocabulary(bundle.vocabulary_dir)
    if vocab.meta.get("stage") != "complete" or "index" not in bundle.manifest.stages:
        raise BundleIncomplete(
            f"{bundle.root}: the vocabulary is unfinished; run `credloc build-map` without "
            "--keep-vocabulary"
        )
    return vocab


def recorded_settings(bundle: MapBundle, default: IndexSettings) -> IndexSettings:
    """The index settings the map's index stage was built with (else ``default``)."""
    signature = bundle.manifest.stages.get("index", {}).get("signature", {})
    known = {f.name for f in fields(IndexSettings)}
    return replace(default, **{k: v for k, v in signature.items() if k in known})


def built_traversals(bundle: MapBundle) -> dict[str, dict[str, str]]:
    """{traversal: {"vocabulary", "fingerprint"}} its global descriptors were built from.

    An index stage from before per-traversal records vouches for every traversal whose
    files exist: a full build writes them all with one vocabulary, and that vocabulary
    last."""
    stage = bundle.manifest.stages.get("index", {})
    if "traversals" in stage:
        return dict(stage["traversals"])
    vsha = vocabulary_checksum(bundle.vocabulary_dir) or ""
    return {
        t: {"vocabulary": vsha, "fingerprint": bundle.fingerprint(t)}
        for t in bundle.traversal_names()
        if bundle.global_path(t).is_file() and bundle.index_path(t).is_file()
    }


def stale_globals(bundle: MapBundle) -> list[str]:
    """Traversals whose global descriptors are missing or not from the current vocabulary."""
    vsha = vocabulary_checksum(bundle.vocabulary_dir)
    built = built_traversals(bundle)
    return [
        t
        for t in bundle.traversal_names()
        if built.get(t) != {"vocabulary": vsha, "fingerprint": bundle.fingerprint(t)}
        or not (bundle.global_path(t).is_file() and bundle.index_path(t).is_file())
    ]


def index_traversals(run: _Build, vocab: VladVocabulary, traversals: Sequence[str]) -> None:
    """Global descriptors and FAISS index of ``traversals`` with ``vocab``; recorded."""
    bundle = run.bundle
    vsha = vocabulary_checksum(bundle.vocabulary_dir) or ""
    built = built_traversals(bundle)
    for t in traversals:
        rows = np.arange(len(bundle.table(t)))
        vecs = vocab.project(_raw_vlads(run, t, vocab.centroids, rows))
        save_global_descriptors(bundle.global_path(t), vecs)
        save_index(
            bundle.index_path(t), build_index(vecs, run.settings.index_kind, seed=run.settings.seed)
        )
        built[t] = {"vocabulary": vsha, "fingerprint": bundle.fingerprint(t)}
    stage = dict(bundle.manifest.stages.get("index", {}))
    stage.update(traversals=built, completed_at=_now())
    bundle.set_stage("index", stage)


def retained_energy(
    vocab: VladVocabulary, raw: npt.NDArray[np.floating]
) -> npt.NDArray[np.float64]:
    """(n,) share of each raw VLAD's centred energy inside the PCA's span (1 without PCA)."""
    if vocab.pca_proj is None or vocab.pca_mean is None:
        return np.ones(len(raw))
    x = np.asarray(raw, np.float64) - vocab.pca_mean
    basis = vocab.pca_proj / np.linalg.norm(vocab.pca_proj, axis=1, keepdims=True)  # unwhitened
    kept = ((x @ basis.T.astype(np.float64)) ** 2).sum(axis=1)
    return np.asarray(kept / np.maximum((x**2).sum(axis=1), 1e-30))


def vocabulary_fit(run: _Build, vocab: VladVocabulary, traversal: str) -> dict[str, Any]:
    """How well the kept vocabulary describes ``traversal`` (see the module docstring).

    Returns the new traversal's and the learned traversals' mean retained energy (on
    up to :data:`FIT_SAMPLE` images each, spread along the traversals), their ratio,
    ``relearn`` (ratio below :data:`RELEARN_RATIO`) and a message saying so.
    """
    learned = [
        t for t in vocab.meta.get("trained_on", run.training()) if t in run.bundle.traversal_names()
    ]
    new_rows = _sample_rows(run.bundle, [traversal], FIT_SAMPLE)[traversal]
    new = retained_energy(vocab, _raw_vlads(run, traversal, vocab.centroids, new_rows))
    base = np.concatenate([
        retained_energy(vocab, _raw_vlads(run, t, vocab.centroids, rows))
        for t, rows in _sample_rows(run.bundle, learned, FIT_SAMPLE).items()
    ]) if learned else np.ones(1)  # fmt: skip
    ratio = float(new.mean() / max(base.mean(), 1e-12))
    relearn = ratio < RELEARN_RATIO
    verdict = "relearn it (build-map without --keep-vocabulary)" if relearn else "it still fits"
    n_pca, dim = int(vocab.meta.get("n_pca_images", 0)), vocab.dim
    small = 0 < n_pca < 4 * dim
    caveat = (
        f"; its PCA was learned from {n_pca} images for {dim} dimensions, so it fits them "
        "closely and any new traversal keeps less (relearning is cheap at this size)"
        if small else ""
    )  # fmt: skip
    return {
        "retained_energy": round(float(new.mean()), 4),
        "learned_retained_energy": round(float(base.mean()), 4),
        "ratio": round(ratio, 4),
        "threshold": RELEARN_RATIO,
        "relearn": relearn,
        "pca_images": n_pca,
        "message": (
            f"kept vocabulary on {traversal}: its PCA keeps {new.mean():.1%} of the VLAD energy "
            f"against {base.mean():.1%} on the {len(learned)} traversals it was learned from "
            f"(ratio {ratio:.2f}, relearn below {RELEARN_RATIO}): {verdict}{caveat}"
        ),
    }


def build_keeping_vocabulary(run: _Build, t0: float) -> dict[str, Any]:
    """``build-map --keep-vocabulary``: extract and index only what the vocabulary lacks."""
    bundle = run.bundle
    vocab = kept_vocabulary(bundle)
    run.settings = recorded_settings(bundle, run.settings)  # index new ones as the others
    todo = stale_globals(bundle)
    counts = extract_features(run, vocab.centroids if run.dense else None, raw_for=set(todo))
    _record_features(run, counts)
    fit = {
        t: vocabulary_fit(run, vocab, t) for t in todo if t not in vocab.meta.get("trained_on", [])
    }
    index_traversals(run, vocab, todo)
    for f in fit.values():
        if f["relearn"]:
            log.warning("%s", f["message"])
    return {
        "preset": run.preset.name,
        "extracted": {t: c[0] for t, c in counts.items()},
        "skipped": {t: c[1] for t, c in counts.items()},
        "index": {"kept_vocabulary": True, "indexed": todo},
        "vocabulary_fit": fit,
        "bytes_per_image": _bytes_per_image(bundle),
        "seconds": round(time.perf_counter() - t0, 2),
    }
