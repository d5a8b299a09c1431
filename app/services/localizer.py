"""The Localizer: one query image -> the best verified map image, or an explicit no-fix.

Pipeline (paper § Location Prediction from Image Retrieval, per-traversal variant):

    decode -> extract (local features) -> retrieve (VLAD + FAISS: top-n of each
    traversal) -> read (the candidates' stored features) -> match (MNN of the query
    against each candidate) -> verify (MAGSAC++ on the best few by putative count;
    n_kpm = inliers)

The winner is the verified candidate with the most inliers; below ``min_inliers`` the
answer is ``no_fix``. Construction loads the tables, indexes and vocabulary only; map
features are read per candidate from each traversal's serving layout
(:class:`app.storage.features.FeatureStore`) through a least-recently-used cache
bounded by ``feature_cache_mb``, so memory does not grow with the map. No HTTP here:
the API and CLI call these methods.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import torch

from app.domain.features.base import LocalFeatureSet
from app.domain.features.presets import DEFAULT_PRESET, FeaturePreset, get_preset, make_extractor
from app.domain.imageio import ImageLimits, decode_image, normalize_image
from app.domain.matching.base import PairMatches, Verification
from app.domain.matching.mutual_nn import MutualNNMatcher
from app.domain.matching.verify import MagsacVerifier
from app.domain.retrieval.candidates import (
    RETRIEVAL_MODES,
    PerTraversalRetriever,
    PooledRetriever,
)
from app.domain.threads import configure_torch_threads, limit_blas_threads
from app.domain.types import InlierMatches, LocalizationResult, RetrievalHit, VerifiedCandidate
from app.storage.bundle import BundleIncomplete, MapBundle
from app.storage.features import FeatureCache, FeatureStore
from app.storage.globals import load_global_descriptors, load_index, load_vocabulary

# Chance inliers. MAGSAC++ always finds some "inliers" among wrong matches. Measured on
# Gardens Point with the defaults (xfeat-1024, 1024 query keypoints, MNN > 0.82, MAGSAC
# 1 px): of all 72,000 ordered pairs of images from different traversals at least 20
# places apart, the 9,862 with >= min_putative (16) putative matches verified to median
# 11, p95 17, p99 21, p99.5 22, max 31 inliers (0.32 % reach 24). The floor sits above
# that upper tail. True same-place pairs reach it 74 % of the time; the rest are weak
# night/day pairs, reported as no_fix rather than as confident fixes.
DEFAULT_MIN_INLIERS = 24
# The floor from which the filters take a fix (`evaluate filters`' product mode; the
# floor above is a single answer's: it keeps chance matches out of an answer that
# stands alone). A filter needs no such floor: the error model's bins for those n_kpm,
# fitted on records at the same floor, carry their wrong-place probability, which the
# filters' robust updates weigh. Of the best candidates the 24 floor turned down on
# Gardens Point with 14 <= n_kpm < 24, 167 of 215 (78 %) were within 10 m of the truth.
# Chosen by cross-validation over the Gardens Point traversals (each fold's floor the
# one with the lowest d_err of the two model filters on the other two folds: 14, 16,
# 14; 14 has the lowest score over all three, 16 is 0.003 m behind):
# bench/fusion_floor_cv.py, docs/filters.md "Weak fixes".
# Not yet served: a map's models are fitted at the localizer's floor (build-error-models),
# and fusing weak fixes with bins fitted without them would not be honest.
FUSION_MIN_INLIERS = 14


@dataclass(frozen=True, slots=True)
class LocalizerConfig:
    """Serving settings (the API's ``LocalizerSettings`` maps onto these names).

    Attributes
    ----------
    mode
        "per-traversal" (top_n of each traversal) or "pooled" (top_n * L overall).
    top_n
        Candidates per traversal.
    query_keypoints
        Keypoints extracted from the query (None: the preset's).
    min_inliers
        n_kpm below which the answer is no_fix (None: :data:`DEFAULT_MIN_INLIERS`).
    match_threshold
        MNN cosine floor (None: the preset's).
    n_verify
        Candidates (most putative matches first) that go through MAGSAC++.
    verify_each_traversal
        Also verify each traversal's candidate with the most putative matches, so every
        traversal that can has a verified fix: the support flag compares them
        (``app/domain/error_model/support.py``).
    min_putative
        Candidates with fewer putative matches are not verified (cannot reach
        ``min_inliers`` anyway once below it).
    """

    mode: str = "per-traversal"
    top_n: int = 3
    query_keypoints: int | None = None
    min_inliers: int | None = None
    match_threshold: float | None = None
    n_verify: int = 5
    verify_each_traversal: bool = True
    min_putative: int = 16
    ransac_threshold_px: float = 1.0  # tighter than 2 px: sharper peak at the true place
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 2000
    verify_workers: int = 2
    feature_cache_mb: float = 256.0  # ~1,800 map images at 1024 XFeat keypoints
    torch_threads: int | None = None
    device: str = "cpu"
    limits: ImageLimits = field(default_factory=ImageLimits)

    def __post_init__(self) -> None:
        if self.mode not in RETRIEVAL_MODES:
            raise ValueError(f"mode must be one of {RETRIEVAL_MODES}, got {self.mode!r}")
        if self.top_n < 1 or self.n_verify < 1:
            raise ValueError("top_n and n_verify must be >= 1")
        if self.feature_cache_mb < 0:
            raise ValueError("feature_cache_mb must be >= 0")

    @property
    def inlier_floor(self) -> int:
        return DEFAULT_MIN_INLIERS if self.min_inliers is None else int(self.min_inliers)


class Localizer:
    """Localise queries against the traversals of a built map bundle.

    Build with :meth:`from_bundle`; thread-safe for concurrent queries.
    """

    def __init__(
        self,
        bundle: MapBundle,
        preset: FeaturePreset,
        traversals: Sequence[str],
        config: LocalizerConfig,
    ) -> None:
        self.bundle = bundle
        self.preset = preset
        self.config = config
        self.traversals = list(traversals)
        configure_torch_threads(config.torch_threads)
        limit_blas_threads()  # see app.domain.threads: spinning BLAS workers stall torch
        self.vocabulary = load_vocabulary(bundle.vocabulary_dir)
        if self.vocabulary.meta.get("stage") == "centroids":
            raise BundleIncomplete(f"{bundle.root}: vocabulary has no PCA yet; finish build-map")
        self.dense = preset.global_source == "dense"
        self._globals: dict[str, np.ndarray] = {}
        self._other_stores: dict[str, FeatureStore] = {}
        self._lock = threading.Lock()
        self.tables = {t: bundle.table(t) for t in self.traversals}
        ids = {t: [str(i) for i in self.tables[t].image_id] for t in self.traversals}
        self.stores = {t: bundle.feature_store(t) for t in self.traversals}  # tables only
        self.cache = FeatureCache(int(config.feature_cache_mb * 1e6))
        self.retriever = self._make_retriever(ids)
        self.extractor = make_extractor(preset, device=config.device)
        self.query_keypoints = config.query_keypoints or preset.query_max_keypoints
        self.matcher = MutualNNMatcher(
            preset.match_threshold if config.match_threshold is None else config.match_threshold
        )
        self.verifier = MagsacVerifier(config.ransac_threshold_px, config.ransac_confidence,
                                       config.ransac_max_iters)  # fmt: skip
        self._pool = ThreadPoolExecutor(max(1, config.verify_workers), "credloc-verify")

    @classmethod
    def from_bundle(
        cls,
        bundle: MapBundle,
        traversals: Sequence[str] | None = None,
        config: LocalizerConfig | None = None,
    ) -> Localizer:
        """Load a built bundle; ``traversals`` None means every role=="database" one.

        The feature preset is the one recorded in the bundle's manifest.
        """
        names = list(traversals) if traversals is not None else bundle.traversal_names("database")
        unknown = [t for t in names if t not in bundle.traversal_names()]
        if unknown or not names:
            raise KeyError(f"traversals {unknown or names} not in {bundle.traversal_names()}")
        preset = get_preset(bundle.manifest.feature_preset or DEFAULT_PRESET)
        return cls(bundle, preset, names, config or LocalizerConfig())

    def close(self) -> None:
        self._pool.shutdown(wait=False)
        for store in [*self.stores.values(), *self._other_stores.values()]:
            store.close()

    # -- construction helpers ---------------------------------------------------------
    def _make_retriever(self, ids: dict[str, list[str]]) -> PerTraversalRetriever | PooledRetriever:
        if self.config.mode == "pooled":
            vecs = {t: load_global_descriptors(self.bundle.global_path(t)) for t in self.traversals}
            return PooledRetriever(vecs, ids)
        indexes = {t: load_index(self.bundle.index_path(t)) for t in self.traversals}
        return PerTraversalRetriever(indexes, ids)

    # -- public entry points ----------------------------------------------------------
    def localize_bytes(
        self, data: bytes, traversals: Sequence[str] | None = None
    ) -> LocalizationResult:
        """Decode (with the configured limits) and localise encoded image bytes.

        Raises ImageDecodeError / ImageTooLarge / DecompressionBomb on bad input.
        """
        t0 = time.perf_counter()
        raw = decode_image(
            data, self.config.limits, grayscale=True, reduce_to=self.preset.long_side
        )
        image = normalize_image(raw, self.preset.long_side)
        return self._from_image(image, traversals, {"decode": _ms(t0)}, t0)

    def localize_image(
        self, image: np.ndarray, traversals: Sequence[str] | None = None
    ) -> LocalizationResult:
        """Localise a decoded image array (any size, grey or colour, 8/16-bit)."""
        t0 = time.perf_counter()
        normalized = normalize_image(image, self.preset.long_side)
        return self._from_image(normalized, traversals, {"decode": _ms(t0)}, t0)

    def localize_features(
        self,
        keypoints: np.ndarray,
        descriptors: np.ndarray,
        image_size: Sequence[int] | np.ndarray,
        traversals: Sequence[str] | None = None,
        max_keypoints: int | None = None,
        global_descriptor: np.ndarray | None = None,
    ) -> LocalizationResult:
        """Localise already-extracted features (e.g. a stored map image).

        Rows must be sorted best first (as extractors and the map store them);
        they are cut to ``max_keypoints`` (default: the query keypoint count), which
        for XFeat gives exactly the features a live query of the same image gets.
        ``global_descriptor`` (dim,) is required when the map uses dense VLAD (the
        dense grid is not stored; a map image's is its row of global.npy, which
        :meth:`localize_stored` passes); keypoint-VLAD maps encode ``descriptors``.
        """
        t0 = time.perf_counter()
        k = max_keypoints or self.query_keypoints
        if global_descriptor is None and self.dense:
            raise ValueError("this map retrieves with dense VLAD: pass global_descriptor")
        feats = LocalFeatureSet(keypoints[:k], descriptors[:k],
                                np.zeros(min(k, len(keypoints)), np.float32),
                                np.asarray(image_size))  # fmt: skip
        g = self.vocabulary.encode(descriptors) if global_descriptor is None else global_descriptor
        return self._localize(feats, g, traversals, {"decode": 0.0, "extract": 0.0}, t0)

    def localize_stored(
        self, traversal: str, image_id: str, traversals: Sequence[str]
    ) -> LocalizationResult:
        """Localise a map image from its stored features and global descriptor.

        Nothing is extracted again: this is the cross-validation path.
        """
        f = self.stored_features(traversal, image_id)
        g = self.stored_global(traversal, image_id)
        return self.localize_features(f.keypoints, f.descriptors, f.image_size, traversals,
                                      global_descriptor=g)  # fmt: skip

    def stored_global(self, traversal: str, image_id: str) -> np.ndarray:
        """A map image's global descriptor (dim,) from its traversal's global.npy."""
        if traversal not in self._globals:
            self._globals[traversal] = load_global_descriptors(
                self.bundle.global_path(traversal), mmap=True
            )
        row = self.bundle.table(traversal).index_of(image_id)
        return np.asarray(self._globals[traversal][row], np.float32)

    def stored_features(self, traversal: str, image_id: str) -> LocalFeatureSet:
        """A map image's stored features (through the cache when its traversal is served)."""
        if traversal in self.stores:
            return self.map_features(traversal, self.tables[traversal].index_of(image_id))
        with self._lock:
            if traversal not in self._other_stores:  # e.g. a held-out query traversal
                self._other_stores[traversal] = self.bundle.feature_store(traversal)
            store = self._other_stores[traversal]
        return store.read(store.row_of(image_id))

    def map_features(self, traversal: str, row: int) -> LocalFeatureSet:
        """A served map image's features (the preset's best keypoints), cached."""
        store = self.stores[traversal]
        return self.cache.get((traversal, row), lambda: store.read(row, self.preset.max_keypoints))

    # -- the pipeline -----------------------------------------------------------------
    def _from_image(
        self,
        image: np.ndarray,
        traversals: Sequence[str] | None,
        timings: dict[str, float],
        t0: float,
    ) -> LocalizationResult:
        t = time.perf_counter()
        feats = self.extractor.extract(image, self.query_keypoints, dense=self.dense)
        timings["extract"] = _ms(t)
        t = time.perf_counter()
        g = self.vocabulary.encode(
            cast(npt.NDArray[np.floating], feats.dense) if self.dense else feats.descriptors
        )
        timings["global"] = _ms(t)
        return self._localize(feats, g, traversals, timings, t0)

    def _localize(
        self,
        feats: LocalFeatureSet,
        global_descriptor: np.ndarray,
        traversals: Sequence[str] | None,
        timings: dict[str, float],
        t0: float,
    ) -> LocalizationResult:
        names = self._check_traversals(traversals)
        encode_ms = timings.pop("global", 0.0)  # VLAD encoding counts as retrieval
        if len(feats) == 0:
            return self._no_fix((), timings, t0, "no keypoints in the query image")
        t = time.perf_counter()
        hits = self.retriever.retrieve(global_descriptor, self.config.top_n, names)
        timings["retrieve"] = _ms(t) + encode_ms
        t = time.perf_counter()
        cands = [self.map_features(h.traversal, h.index) for h in hits]
        timings["read"] = _ms(t)
        t = time.perf_counter()
        matches = self._match(feats, cands)
        timings["match"] = _ms(t)
        t = time.perf_counter()
        verified, masks = self._verify(feats, hits, cands, matches)
        timings["verify"] = _ms(t)
        if not verified or verified[0].n_kpm < self.config.inlier_floor:
            best = verified[0].n_kpm if verified else 0
            why = f"best candidate has n_kpm={best} < min_inliers={self.config.inlier_floor}"
            return self._no_fix(tuple(verified), timings, t0, why)
        timings["total"] = _ms(t0)
        inliers = self._inliers(feats, hits, cands, matches, masks, verified[0])
        return LocalizationResult("ok", verified[0], tuple(verified), timings, inliers=inliers)

    def _check_traversals(self, traversals: Sequence[str] | None) -> list[str]:
        if traversals is None:
            return self.traversals
        missing = [t for t in traversals if t not in self.traversals]
        if missing:
            raise KeyError(f"traversals {missing} are not loaded; loaded: {self.traversals}")
        return list(traversals)

    def _match(self, feats: LocalFeatureSet, cands: list[LocalFeatureSet]) -> list[PairMatches]:
        if not cands:
            return []
        query = torch.from_numpy(np.ascontiguousarray(feats.descriptors, np.float32))
        return self.matcher.match_each(query, [torch.from_numpy(c.descriptors) for c in cands])

    def _verify(
        self,
        feats: LocalFeatureSet,
        hits: list[RetrievalHit],
        cands: list[LocalFeatureSet],
        matches: list[PairMatches],
    ) -> tuple[list[VerifiedCandidate], dict[int, npt.NDArray[np.bool_]]]:
        """Verified candidates, best first, and each one's inlier mask by hit number."""
        order = sorted(range(len(hits)), key=lambda i: (-len(matches[i]), -hits[i].score))
        chosen = [
            i for i in order[: self.config.n_verify] if len(matches[i]) >= self.config.min_putative
        ]
        if self.config.verify_each_traversal:  # each traversal's best by putative count
            have = {hits[i].traversal for i in chosen}
            for i in order[self.config.n_verify :]:
                if hits[i].traversal not in have and len(matches[i]) >= self.config.min_putative:
                    chosen.append(i)
                    have.add(hits[i].traversal)

        def run(i: int) -> Verification:
            m, map_kp = matches[i], cands[i].keypoints
            return self.verifier.verify(feats.keypoints[m.query_idx], map_kp[m.map_idx])

        checks = list(self._pool.map(run, chosen)) if len(chosen) > 1 else [run(i) for i in chosen]
        out = [
            self._candidate(hits[i], len(matches[i]), v.n_inliers)
            for i, v in zip(chosen, checks, strict=True)
        ]
        masks = {i: v.inlier_mask for i, v in zip(chosen, checks, strict=True)}
        return sorted(out, key=lambda c: (-c.n_kpm, -c.n_putative, -c.retrieval_score)), masks

    def _inliers(
        self,
        feats: LocalFeatureSet,
        hits: list[RetrievalHit],
        cands: list[LocalFeatureSet],
        matches: list[PairMatches],
        masks: dict[int, npt.NDArray[np.bool_]],
        winner: VerifiedCandidate,
    ) -> InlierMatches | None:
        """The winner's inlier correspondences (for drawing them), in working pixels."""
        i = next((i for i in masks if (hits[i].traversal, hits[i].index) ==
                  (winner.traversal, winner.index)), None)  # fmt: skip
        if i is None or masks[i].shape[0] != len(matches[i]):
            return None
        m, keep, cand = matches[i], masks[i], cands[i]
        qsize = np.asarray(feats.image_size).reshape(-1).tolist()
        msize = np.asarray(cand.image_size).reshape(-1).tolist()
        return InlierMatches(np.asarray(feats.keypoints[m.query_idx][keep], np.float64),
                             np.asarray(cand.keypoints[m.map_idx][keep], np.float64),
                             (int(qsize[0]), int(qsize[1])), (int(msize[0]), int(msize[1])))  # fmt: skip

    def _candidate(self, hit: RetrievalHit, n_putative: int, n_kpm: int) -> VerifiedCandidate:
        pose = self.tables[hit.traversal].pose(hit.index)
        return VerifiedCandidate(hit.traversal, hit.index, hit.image_id, pose, n_putative,
                                 n_kpm, hit.score)  # fmt: skip

    def _no_fix(
        self,
        candidates: tuple[VerifiedCandidate, ...],
        timings: dict[str, float],
        t0: float,
        reason: str,
    ) -> LocalizationResult:
        timings = {"retrieve": 0.0, "read": 0.0, "match": 0.0, "verify": 0.0, **timings,
                   "total": _ms(t0)}  # fmt: skip
        return LocalizationResult("no_fix", None, candidates, timings, reason)

    def with_config(self, **changes: Any) -> LocalizerConfig:
        """A copy of this localizer's config with ``changes`` (for evaluation sweeps)."""
        return replace(self.config, **changes)


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1000.0, 3)


def _candidate_dict(c: VerifiedCandidate) -> dict[str, Any]:
    return {
        "traversal": c.traversal,
        "image_id": c.image_id,
        "index": c.index,
        "position": {"x": c.pose.x, "y": c.pose.y},
        "heading": c.pose.heading,
        "n_kpm": c.n_kpm,
        "n_putative": c.n_putative,
        "retrieval_score": round(c.retrieval_score, 6),
    }


def result_to_dict(result: LocalizationResult) -> dict[str, Any]:
    """JSON-ready dict: status, reason, the winner's fields flattened, candidates, timings.

    For ``no_fix`` the winner fields (position, heading, traversal, image_id, n_kpm)
    are None; ``candidates`` still lists what was verified.
    """
    w = result.winner
    top = _candidate_dict(w) if w is not None else dict.fromkeys(
        ("traversal", "image_id", "index", "position", "heading", "n_kpm", "n_putative",
         "retrieval_score"))  # fmt: skip
    return {
        "status": result.status,
        "reason": result.reason,
        **top,
        "candidates": [_candidate_dict(c) for c in result.candidates],
        "timings_ms": dict(result.timings_ms),
    }
