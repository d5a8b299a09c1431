"""The Localizer end to end on a small synthetic map, plus real-image checks.

The synthetic map: 10 places, each a random scene of shapes; traversals "a" and "b"
(database) and "q" (query role) see every place with their own lighting, noise and
a small viewpoint shift, so the right answer for q/i is place i.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from app.domain.errors import DecompressionBomb, ImageDecodeError, ImageTooLarge
from app.domain.imageio import ImageLimits
from app.pipeline.mapbuild import build_map
from app.services.localizer import (
    DEFAULT_MIN_INLIERS,
    Localizer,
    LocalizerConfig,
    result_to_dict,
)
from app.storage.bundle import MapBundle, open_bundle
from app.storage.hloc_features import export_hloc, iter_hloc
from app.storage.tables import TraversalTable

N_PLACES = 10
VIEWS = {"a": (1.0, 0.0, 0), "b": (0.7, 0.1, 6), "q": (1.2, -0.05, -8)}  # gain, bias, shift


def scene(seed: int, h: int = 480, w: int = 640) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 110, np.uint8)
    for _ in range(160):
        x, y, a, b = (int(v) for v in rng.integers([0, 0, 5, 5], [w, h, 50, 50]))
        col = int(rng.integers(0, 255))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + a, y + b), col, -1)
        else:
            cv2.circle(img, (x, y), a // 2, col, -1)
    return img


def view(place: int, traversal: str) -> np.ndarray:
    gain, bias, shift = VIEWS[traversal]
    img = np.roll(scene(place).astype(np.float32), shift, axis=1) * gain + 255 * bias
    noise = np.random.default_rng(place * 31 + len(traversal)).normal(0, 3, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()


def make_bundle(root: Path) -> MapBundle:
    bundle = MapBundle.create(root, "synthetic", source={"kind": "test"})
    for name, role in (("a", "database"), ("b", "database"), ("q", "query")):
        n = N_PLACES
        table = TraversalTable(
            name=name, condition=name, image_id=np.array([f"{name}{i:02d}" for i in range(n)]),
            file=np.array([f"{i:02d}.jpg" for i in range(n)]), timestamp=np.arange(n, dtype=float),
            x=np.arange(n) * 10.0, y=np.zeros(n), heading=np.zeros(n),
        )  # fmt: skip
        images = ((f"{i:02d}.jpg", jpeg(view(i, name))) for i in range(n))
        bundle.add_traversal(table, images, role=role)
    return bundle


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> MapBundle:
    root = tmp_path_factory.mktemp("loc") / "synthetic"
    make_bundle(root)
    build_map(root, progress=False)
    return open_bundle(root, require=("features", "index"))


@pytest.fixture(scope="module")
def localizer(built: MapBundle) -> Localizer:
    return Localizer.from_bundle(
        built, config=LocalizerConfig(limits=ImageLimits(max_pixels=2_000_000))
    )


def test_defaults_load_the_database_traversals(localizer: Localizer) -> None:
    assert localizer.traversals == ["a", "b"]
    assert localizer.preset.name == "xfeat-1024"


def test_an_image_matched_against_itself_wins_with_its_own_position(
    localizer: Localizer, built: MapBundle
) -> None:
    data = built.image_path("a", 4).read_bytes()
    r = localizer.localize_bytes(data)
    assert r.status == "ok" and r.winner is not None
    assert (r.winner.traversal, r.winner.index, r.winner.image_id) == ("a", 4, "a04")
    assert r.winner.pose == built.table("a").pose(4)
    assert r.winner.n_kpm >= 200
    assert r.candidates[0] == r.winner
    assert all(c.n_kpm <= r.winner.n_kpm for c in r.candidates)
    assert set(r.timings_ms) >= {"decode", "extract", "retrieve", "match", "verify", "total"}


@pytest.mark.parametrize("place", range(0, N_PLACES, 3))
def test_query_traversal_images_find_their_place(localizer: Localizer, place: int) -> None:
    r = localizer.localize_image(view(place, "q"))
    assert r.status == "ok" and r.winner is not None and r.winner.index == place


def test_blank_query_is_no_fix(localizer: Localizer) -> None:
    r = localizer.localize_image(np.full((480, 640), 128, np.uint8))
    assert r.status == "no_fix" and r.winner is None and "keypoints" in (r.reason or "")


def test_noise_query_is_no_fix(localizer: Localizer, rng: np.random.Generator) -> None:
    r = localizer.localize_bytes(jpeg(rng.integers(0, 255, (480, 640), dtype=np.uint8)))
    assert r.status == "no_fix" and r.winner is None
    assert f"< min_inliers={DEFAULT_MIN_INLIERS}" in (r.reason or "")


def test_bad_bytes_raise_domain_errors(localizer: Localizer, rng: np.random.Generator) -> None:
    with pytest.raises(ImageDecodeError):
        localizer.localize_bytes(b"")
    with pytest.raises(ImageDecodeError):
        localizer.localize_bytes(b"GIF89a but not really")
    big = cv2.imencode(".png", rng.integers(0, 255, (1500, 1500), dtype=np.uint8))[1].tobytes()
    with pytest.raises(ImageTooLarge):
        localizer.localize_bytes(big)
    bomb = cv2.imencode(".png", np.zeros((1500, 1500), np.uint8))[1].tobytes()
    with pytest.raises(DecompressionBomb):
        localizer.localize_bytes(bomb)


def test_stored_features_localize_without_extraction(
    localizer: Localizer, built: MapBundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    live = localizer.localize_bytes(built.image_path("q", 6).read_bytes(), traversals=["b"])

    def no_extract(*args: object) -> None:
        raise AssertionError("stored features must not be extracted again")

    monkeypatch.setattr(localizer.extractor, "extract", no_extract)
    stored = localizer.stored_features("q", "q06")
    g = localizer.stored_global("q", "q06")
    r = localizer.localize_features(
        stored.keypoints, stored.descriptors, stored.image_size, ["b"], global_descriptor=g
    )
    assert r.winner is not None and live.winner is not None
    assert (
        (r.winner.traversal, r.winner.index)
        == (live.winner.traversal, live.winner.index)
        == ("b", 6)
    )
    assert {c.traversal for c in r.candidates} == {"b"}
    again = localizer.localize_stored("a", "a02", ["b"])  # a loaded traversal: from memory
    assert again.winner is not None and again.winner.index == 2


def test_unloaded_traversals_are_refused(localizer: Localizer) -> None:
    f = localizer.stored_features("q", "q01")
    g = localizer.stored_global("q", "q01")
    with pytest.raises(KeyError, match="not loaded"):
        localizer.localize_features(f.keypoints, f.descriptors, f.image_size, ["q"], None, g)
    with pytest.raises(ValueError, match="dense VLAD: pass global_descriptor"):
        localizer.localize_features(f.keypoints, f.descriptors, f.image_size, ["a"])


def test_result_to_dict_is_json(localizer: Localizer, built: MapBundle) -> None:
    ok = result_to_dict(localizer.localize_bytes(built.image_path("b", 1).read_bytes()))
    json.dumps(ok)
    assert ok["status"] == "ok" and ok["traversal"] == "b" and ok["image_id"] == "b01"
    assert ok["position"] == {"x": 10.0, "y": 0.0} and isinstance(ok["heading"], float)
    assert ok["n_kpm"] > 0 and set(ok["timings_ms"]) >= {"decode", "extract", "total"}
    bad = result_to_dict(localizer.localize_image(np.zeros((100, 100), np.uint8)))
    json.dumps(bad)
    assert bad["status"] == "no_fix" and bad["position"] is None and bad["reason"]


def test_pooled_mode(built: MapBundle) -> None:
    loc = Localizer.from_bundle(built, config=LocalizerConfig(mode="pooled", top_n=2))
    r = loc.localize_image(view(3, "q"))
    assert r.winner is not None and r.winner.index == 3
    assert len(loc.retriever.retrieve(loc.stored_global("q", "q03"), 2)) == 4


# -- real images ---------------------------------------------------------------------

GP_MAP = ("day_right", "night_right")


@pytest.fixture(scope="module")
def gp_small(gardens_point_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> MapBundle:
    """Gardens Point, first 30 places of day_left (query) and two map traversals."""
    src = open_bundle(gardens_point_bundle)
    root = tmp_path_factory.mktemp("gp_small") / "gp"
    bundle = MapBundle.create(root, "gp-small", source=src.manifest.source)
    for name in ("day_left", *GP_MAP):
        table = src.table(name).subset(np.arange(30))
        files = (
            (str(f), (src.traversal_dir(name) / "images" / str(f)).read_bytes()) for f in table.file
        )
        bundle.add_traversal(table, files, role="query" if name == "day_left" else "database")
    build_map(root, progress=False)
    return open_bundle(root, require=("features", "index"))


@pytest.mark.realdata
@pytest.mark.slow
def test_real_image_matched_against_itself(gp_small: MapBundle) -> None:
    loc = Localizer.from_bundle(gp_small)
    for traversal, row in (("day_right", 12), ("night_right", 25)):
        r = loc.localize_bytes(gp_small.image_path(traversal, row).read_bytes())
        assert r.winner is not None
        assert (r.winner.traversal, r.winner.index) == (traversal, row)
        assert r.winner.pose == gp_small.table(traversal).pose(row)


@pytest.mark.realdata
@pytest.mark.slow
def test_real_queries_from_another_traversal(gp_small: MapBundle) -> None:
    loc = Localizer.from_bundle(gp_small)
    hits = 0
    for row in range(0, 30, 3):
        r = loc.localize_bytes(gp_small.image_path("day_left", row).read_bytes())
        hits += r.winner is not None and abs(r.winner.index - row) <= 2
    assert hits >= 9


def test_bundle_copy_keeps_working(built: MapBundle, tmp_path: Path) -> None:
    """A bundle is self-contained: a copied folder localises the same."""
    shutil.copytree(built.root, tmp_path / "copy")
    loc = Localizer.from_bundle(open_bundle(tmp_path / "copy", require=("features", "index")))
    r = loc.localize_image(view(8, "q"))
    assert r.winner is not None and r.winner.index == 8


def _padded_from_hloc(bundle: MapBundle, traversal: str, h5: Path, k: int) -> tuple:
    """The map as the localizer held it before per-image reads: features.h5, padded to k."""
    with bundle.feature_store(traversal) as store:
        export_hloc(store, h5)
    ids = [str(i) for i in bundle.table(traversal).image_id]
    sets = [f for _, f in iter_hloc(h5, ids)]
    desc = torch.zeros((len(sets), k, sets[0].descriptor_dim), dtype=torch.float16)
    counts = torch.tensor([min(k, len(f)) for f in sets])
    for i, f in enumerate(sets):
        desc[i, : counts[i]] = torch.from_numpy(f.descriptors[:k].astype(np.float16))
    return desc, counts, [f.keypoints[:k] for f in sets]


def test_n_kpm_per_query_is_what_the_in_memory_map_gave(
    built: MapBundle, localizer: Localizer, tmp_path: Path
) -> None:
    """Candidates read on demand verify to the same n_kpm as the padded in-memory map."""
    k = localizer.preset.max_keypoints
    ref = {t: _padded_from_hloc(built, t, tmp_path / f"{t}.h5", k) for t in localizer.traversals}
    cfg = localizer.config
    compared = 0
    for query in ("q", "a"):
        db = [t for t in localizer.traversals if t != query]
        for image_id in built.table(query).image_id:
            r = localizer.localize_stored(query, str(image_id), db)
            f = localizer.stored_features(query, str(image_id))
            hits = localizer.retriever.retrieve(
                localizer.stored_global(query, str(image_id)), cfg.top_n, db
            )
            q = torch.from_numpy(f.descriptors[: localizer.query_keypoints].astype(np.float32))
            cand = torch.stack([ref[h.traversal][0][h.index] for h in hits])
            counts = torch.stack([ref[h.traversal][1][h.index] for h in hits])
            matches = localizer.matcher.match_batch(q, cand, counts)
            order = sorted(range(len(hits)), key=lambda i: (-len(matches[i]), -hits[i].score))
            expected = {}
            for i in order[: cfg.n_verify]:
                if len(matches[i]) >= cfg.min_putative:
                    m, kp = matches[i], ref[hits[i].traversal][2][hits[i].index]
                    v = localizer.verifier.verify(f.keypoints[m.query_idx], kp[m.map_idx])
                    expected[(hits[i].traversal, hits[i].index)] = v.n_inliers
            got = {(c.traversal, c.index): c.n_kpm for c in r.candidates}
            assert got == expected, image_id
            compared += len(got)
    assert compared >= 2 * N_PLACES  # most queries verify at least one candidate
