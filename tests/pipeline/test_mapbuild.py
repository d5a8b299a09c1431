"""build-map: stages, resumability, presets through the manifest, storage budgets."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.domain.features.base import LocalFeatureSet
from app.domain.features.presets import make_extractor
from app.domain.features.sift import SiftLocalFeatures
from app.pipeline.mapbuild import IndexSettings, build_map
from app.services.localizer import Localizer
from app.storage.bundle import BundleError, MapBundle, open_bundle
from app.storage.features import is_published
from app.storage.globals import load_index, load_vocabulary
from app.storage.tables import TraversalTable

ROLES = {"a": "database", "b": "database", "q": "query"}
N = 6


def scene(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((480, 640), 100, np.uint8)
    for _ in range(150):
        x, y, r = (int(v) for v in rng.integers([0, 0, 3], [640, 480, 30]))
        cv2.circle(img, (x, y), r, int(rng.integers(0, 255)), -1)
    return img


def make_bundle(root: Path) -> MapBundle:
    bundle = MapBundle.create(root, "mini", source={"kind": "test"})
    for k, (name, role) in enumerate(ROLES.items()):
        table = TraversalTable(
            name=name, condition=name, image_id=np.array([f"{name}{i}" for i in range(N)]),
            file=np.array([f"{i}.png" for i in range(N)]), timestamp=np.arange(N, dtype=float),
            x=np.arange(N) * 5.0, y=np.zeros(N), heading=np.zeros(N),
        )  # fmt: skip
        imgs = ((f"{i}.png", cv2.imencode(".png", np.roll(scene(i), 4 * k, 1))[1].tobytes())
                for i in range(N))  # fmt: skip
        bundle.add_traversal(table, imgs, role=role)
    return bundle


class CountingExtractor:
    """Wraps an extractor, counts calls, and can fail after a number of images."""

    def __init__(self, inner, fail_after: int | None = None) -> None:  # type: ignore[no-untyped-def]
        self.inner, self.fail_after, self.calls = inner, fail_after, 0
        self.name, self.descriptor_dim = inner.name, inner.descriptor_dim
        self.max_keypoints, self.has_dense = inner.max_keypoints, inner.has_dense

    def extract(
        self, image: np.ndarray, max_keypoints: int | None = None, dense: bool = False
    ) -> LocalFeatureSet:
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("simulated kill")
        self.calls += 1
        return self.inner.extract(image, max_keypoints, dense)


@pytest.fixture(scope="module")
def xfeat():  # type: ignore[no-untyped-def]
    return make_extractor("xfeat-1024")


def test_build_records_stages_and_meets_storage_budgets(tmp_path: Path, xfeat) -> None:  # type: ignore[no-untyped-def]
    make_bundle(tmp_path / "m")
    summary = build_map(tmp_path / "m", progress=False, extractor=xfeat)
    bundle = open_bundle(tmp_path / "m", require=("features", "index"))
    assert bundle.manifest.feature_preset == "xfeat-1024" == summary["preset"]
    assert summary["extracted"] == {"a": N, "b": N, "q": N} and summary["index"] == "built"
    assert summary["bytes_per_image"]["features"] <= 150_000
    assert summary["bytes_per_image"]["global"] <= 2048
    vocab = load_vocabulary(bundle.vocabulary_dir)
    meta = json.loads((bundle.vocabulary_dir / "vocabulary.json").read_text())
    assert meta["format_version"] == 1 and meta["k"] == 64 and vocab.dim <= 512
    assert meta["trained_on"] == ["a", "b"]  # the query-role traversal never shapes the map
    assert meta["global_source"] == "dense" and meta["stage"] == "complete"
    for t in ROLES:
        assert load_index(bundle.index_path(t)).ntotal == N
        with bundle.feature_store(t) as store:
            assert store.read(0).descriptors.dtype == np.float16 and len(store) == N


def test_rebuild_is_resumable(tmp_path: Path, xfeat) -> None:  # type: ignore[no-untyped-def]
    make_bundle(tmp_path / "m")
    pilot = 2 * N  # dense-VLAD centroids: one pass over the database images first
    first = CountingExtractor(xfeat, fail_after=pilot + N + 3)  # dies in the 2nd traversal
    with pytest.raises(KeyboardInterrupt):
        build_map(tmp_path / "m", progress=False, extractor=first, chunk_images=2)
    bundle = open_bundle(tmp_path / "m")
    assert is_published(bundle.features_dir("a")) and not is_published(bundle.features_dir("b"))
    assert len(list((bundle.features_dir("b") / "chunks").glob("*.npz"))) == 1  # 2 of 3 done
    assert "features" not in bundle.manifest.stages
    second = CountingExtractor(xfeat)  # the saved centroids spare the pilot
    summary = build_map(tmp_path / "m", progress=False, extractor=second, chunk_images=2)
    assert second.calls == 3 * N - (N + 2)
    assert summary["extracted"] == {"a": 0, "b": N - 2, "q": N}
    third = CountingExtractor(xfeat)
    again = build_map(tmp_path / "m", progress=False, extractor=third)
    assert third.calls == 0 and again["index"] == "up to date"


def test_preset_round_trips_through_the_bundle(tmp_path: Path) -> None:
    make_bundle(tmp_path / "m")
    build_map(tmp_path / "m", preset="sift-clahe", progress=False,
              settings=IndexSettings(vocab_size=16, pca_dim=8))  # fmt: skip
    bundle = open_bundle(tmp_path / "m", require=("features", "index"))
    assert bundle.manifest.feature_preset == "sift-clahe"
    with bundle.feature_store("a") as store:
        assert store.preset == "sift-clahe" and store.dim == 128
    loc = Localizer.from_bundle(bundle)
    assert loc.preset.name == "sift-clahe" and isinstance(loc.extractor, SiftLocalFeatures)
    r = loc.localize_bytes(bundle.image_path("q", 3).read_bytes())
    assert r.winner is not None and r.winner.index == 3
    with pytest.raises(BundleError, match="preset 'sift-clahe'"):
        build_map(tmp_path / "m", preset="xfeat-1024", progress=False)
    assert build_map(tmp_path / "m", progress=False, settings=IndexSettings(
        vocab_size=16, pca_dim=8))["index"] == "up to date"  # fmt: skip


def test_approximate_index_option(tmp_path: Path, xfeat) -> None:  # type: ignore[no-untyped-def]
    make_bundle(tmp_path / "m")
    build_map(tmp_path / "m", progress=False, extractor=xfeat,
              settings=IndexSettings(index_kind="hnsw", pca_dim=None))  # fmt: skip
    bundle = open_bundle(tmp_path / "m", require=("index",))
    assert load_index(bundle.index_path("a")).kind == "hnsw"
    assert load_vocabulary(bundle.vocabulary_dir).dim == 64 * 64


def test_cli_index_kinds_are_the_index_module_kinds() -> None:
    from app.cli import build_parser
    from app.domain.retrieval.faiss_index import INDEX_KINDS

    parser = build_parser()
    for kind in INDEX_KINDS:
        assert parser.parse_args(["build-map", "b", "--index-kind", kind]).index_kind == kind
    with pytest.raises(SystemExit):
        parser.parse_args(["build-map", "b", "--index-kind", "lsh"])


@pytest.mark.parametrize("command", [["build-error-models", "b"],
                                     ["evaluate", "calibration", "b", "--queries", "q"]])  # fmt: skip
def test_cli_pair_correlation_is_auto_or_a_fraction(command: list[str]) -> None:
    from app.cli import _error_model_config, build_parser

    parser = build_parser()
    assert _error_model_config(parser.parse_args(command)).pair_correlation is None  # estimated
    auto = parser.parse_args([*command, "--pair-correlation", "auto"])
    assert _error_model_config(auto).pair_correlation is None
    fixed = parser.parse_args([*command, "--pair-correlation", "0.3"])
    assert _error_model_config(fixed).pair_correlation == 0.3
    for bad in ("1.5", "-0.1", "x"):
        with pytest.raises(SystemExit):
            parser.parse_args([*command, "--pair-correlation", bad])


def test_re_roling_a_traversal_relearns_the_vocabulary_only(tmp_path: Path, xfeat) -> None:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    make_bundle(tmp_path / "m")
    build_map(tmp_path / "m", progress=False, extractor=xfeat)
    bundle = open_bundle(tmp_path / "m")
    roles = tuple(replace(t, role="query" if t.name == "b" else t.role)
                  for t in bundle.manifest.traversals)  # fmt: skip
    bundle.update_manifest(traversals=roles)
    counting = CountingExtractor(xfeat)
    summary = build_map(tmp_path / "m", progress=False, extractor=counting)
    assert summary["extracted"] == {"a": 0, "b": 0, "q": 0} and summary["index"] == "built"
    assert counting.calls == N + 3 * N  # pilot on "a", then dense VLADs of every image
    meta = json.loads((tmp_path / "m" / "vocabulary" / "vocabulary.json").read_text())
    assert meta["trained_on"] == ["a"]


def test_a_features_h5_bundle_is_converted_without_extraction(tmp_path: Path, xfeat) -> None:  # type: ignore[no-untyped-def]
    import shutil

    from app.storage.bundle import BundleIncomplete
    from app.storage.hloc_features import export_hloc

    make_bundle(tmp_path / "m")
    build_map(tmp_path / "m", progress=False, extractor=xfeat)
    bundle = open_bundle(tmp_path / "m")
    stage = bundle.manifest.stages["features"]
    before = {}
    for t in ROLES:  # what a bundle built before the serving layout holds
        with bundle.feature_store(t) as store:
            before[t] = list(store.iter())
            export_hloc(store, bundle.hloc_features_path(t))
        shutil.rmtree(bundle.features_dir(t))
    with pytest.raises(BundleIncomplete, match=f"run `credloc build-map {bundle.root}` once"):
        open_bundle(tmp_path / "m", require=("features",))
    counting = CountingExtractor(xfeat)
    summary = build_map(tmp_path / "m", progress=False, extractor=counting)
    assert counting.calls == 0 and summary["index"] == "up to date"
    bundle = open_bundle(tmp_path / "m", require=("features", "index"))
    assert bundle.manifest.stages["features"] == stage  # so cached pair records stay valid
    for t in ROLES:
        assert not bundle.hloc_features_path(t).exists()  # one stored copy
        with bundle.feature_store(t) as store:
            for (i, a), (j, b) in zip(before[t], store.iter(), strict=True):
                assert i == j
                np.testing.assert_array_equal(a.descriptors, b.descriptors)
                np.testing.assert_array_equal(a.keypoints, b.keypoints)


def test_keep_vocabulary_needs_a_vocabulary_to_keep(tmp_path: Path) -> None:
    from app.storage.bundle import BundleIncomplete

    make_bundle(tmp_path / "m")
    with pytest.raises(BundleIncomplete, match="no vocabulary to keep"):
        build_map(tmp_path / "m", progress=False, keep_vocabulary=True)


def test_keep_vocabulary_indexes_only_what_it_lacks(tmp_path: Path, xfeat) -> None:  # type: ignore[no-untyped-def]
    make_bundle(tmp_path / "m")
    build_map(tmp_path / "m", progress=False, extractor=xfeat)
    before = {t: (tmp_path / "m" / "traversals" / t / "global.npy").read_bytes() for t in ROLES}
    counting = CountingExtractor(xfeat)
    summary = build_map(tmp_path / "m", progress=False, extractor=counting, keep_vocabulary=True)
    assert counting.calls == 0 and summary["index"] == {"kept_vocabulary": True, "indexed": []}
    after = {t: (tmp_path / "m" / "traversals" / t / "global.npy").read_bytes() for t in ROLES}
    assert after == before
