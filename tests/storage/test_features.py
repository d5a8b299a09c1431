"""The serving feature layout: chunked atomic writes, publish, per-image reads, the cache."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from app.domain.features.base import LocalFeatureSet
from app.storage.feature_writer import FeatureStoreWriter
from app.storage.features import (
    LAYOUT_FILE,
    LAYOUT_FORMAT_VERSION,
    FeatureCache,
    FeatureFileError,
    FeaturesNotConverted,
    FeatureStore,
    is_published,
)

PRESET = "xfeat-1024"


def feats(rng: np.random.Generator, n: int, dim: int = 64) -> LocalFeatureSet:
    d = rng.standard_normal((n, dim)).astype(np.float32)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return LocalFeatureSet(rng.uniform(0, 600, (n, 2)), d.astype(np.float16),
                           np.sort(rng.random(n))[::-1], np.array([640, 360 + n]))  # fmt: skip


def writer(directory: Path, ids: list[str], preset: str = PRESET) -> FeatureStoreWriter:
    return FeatureStoreWriter(directory, preset, np.float16, ids)


def write_all(w: FeatureStoreWriter, items: list[LocalFeatureSet], size: int = 2) -> None:
    for rows in w.chunks(w.todo_rows(), size):
        w.write_chunk(rows, [items[r] for r in rows])


def assert_same(a: LocalFeatureSet, b: LocalFeatureSet) -> None:
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.scores, b.scores.astype(np.float16).astype(np.float32))
    assert a.image_size.tolist() == b.image_size.tolist()


def test_round_trip_is_exact_per_image(rng: np.random.Generator, tmp_path: Path) -> None:
    ids = ["img0", "seq/img1", "empty", "img3", "img4"]
    items = [feats(rng, n) for n in (100, 7, 0, 33, 1)]
    w = writer(tmp_path / "features", ids)
    write_all(w, items)
    meta = w.publish()
    assert meta["n_images"] == 5 and meta["n_keypoints"] == 141
    assert meta["format_version"] == LAYOUT_FORMAT_VERSION
    assert not (tmp_path / "features" / "chunks").exists()  # chunks go once published
    with FeatureStore.open(tmp_path / "features", PRESET, ids) as store:
        assert store.counts.tolist() == [100, 7, 0, 33, 1] and store.dim == 64
        for r, f in enumerate(items):
            back = store.read(r)
            assert back.descriptors.dtype == np.float16
            assert_same(back, f)
        cut = store.read(0, max_keypoints=10)  # the best 10 rows, read without the rest
        np.testing.assert_array_equal(cut.descriptors, items[0].descriptors[:10])
        np.testing.assert_array_equal(cut.keypoints, items[0].keypoints[:10])
        assert store.row_of("seq/img1") == 1
        assert [i for i, _ in store.iter([3, 1])] == ["img3", "seq/img1"]
        with pytest.raises(FeatureFileError, match="no features for image 'zz'"):
            store.row_of("zz")


def test_records_meet_the_storage_budget(rng: np.random.Generator, tmp_path: Path) -> None:
    ids = [f"i{k}" for k in range(8)]
    w = writer(tmp_path / "features", ids)
    write_all(w, [feats(rng, 1024) for _ in ids], size=4)
    w.publish()
    total = sum(p.stat().st_size for p in (tmp_path / "features").iterdir())
    # 1024 XFeat keypoints: 8 (xy) + 128 (64 fp16) + 2 (score) bytes each = 141,312 bytes
    assert total / len(ids) <= 150_000


def test_a_rerun_skips_finished_chunks_and_ignores_a_torn_write(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    ids = [f"i{k}" for k in range(6)]
    items = [feats(rng, 5) for _ in ids]
    w = writer(tmp_path / "features", ids)
    first = w.chunks(w.todo_rows(), 2)[0]
    w.write_chunk(first, [items[r] for r in first])
    # what a task killed inside atomic_write leaves: a temporary name, never *.npz
    (w.chunks_dir / f".{w.chunk_key([2, 3])}.npz.x1y2.tmp").write_bytes(b"PK\x03\x04torn")
    assert w.has_chunk(w.chunk_key(first)) and not w.has_chunk(w.chunk_key([2, 3]))
    assert w.todo_rows().tolist() == [2, 3, 4, 5]
    with pytest.raises(FeatureFileError, match="4 images have no features yet"):
        w.publish()
    assert not is_published(w.directory)
    write_all(w, items)
    w.publish()
    with FeatureStore.open(w.directory, PRESET, ids) as store:
        assert_same(store.read(4), items[4])
    assert w.todo_rows().tolist() == [] and w.up_to_date()


def test_chunks_of_another_table_or_preset_are_not_used(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    items = [feats(rng, 4) for _ in range(3)]
    old = writer(tmp_path / "features", ["x", "y", "z"])
    write_all(old, items, size=3)
    other = writer(tmp_path / "features", ["x", "y", "z"], preset="sift-clahe")
    assert other.todo_rows().tolist() == [0, 1, 2]
    renamed = writer(tmp_path / "features", ["x", "b", "z"])
    assert renamed.todo_rows().tolist() == [0, 1, 2]  # the chunk's ids differ at row 1
    assert old.chunk_key([0, 1]) != renamed.chunk_key([0, 1])


def test_republish_reuses_published_images_and_keeps_open_readers_working(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    items = {k: feats(rng, 3 + i) for i, k in enumerate("abcd")}
    w = writer(tmp_path / "features", ["a", "b", "c"])
    write_all(w, [items[k] for k in "abc"])
    w.publish()
    reader = FeatureStore.open(tmp_path / "features", PRESET)
    grown = writer(tmp_path / "features", ["a", "d", "c", "b"])  # one image added, reordered
    assert grown.todo_rows().tolist() == [1]
    write_all(grown, [items[k] for k in "adcb"])
    grown.publish()
    with FeatureStore.open(tmp_path / "features", PRESET, ["a", "d", "c", "b"]) as store:
        for r, k in enumerate("adcb"):
            assert_same(store.read(r), items[k])
    files = sorted(p.suffix for p in (tmp_path / "features").iterdir())
    assert files == [".bin", ".json", ".npz"]  # the previous generation is gone ...
    assert_same(reader.read(2), items["c"])  # ... but an open reader still reads it
    reader.close()


def test_close_waits_for_reads_in_flight_and_refuses_later_ones(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    w = writer(tmp_path / "features", ["a"])
    write_all(w, [feats(rng, 5)])
    w.publish()
    store = FeatureStore.open(tmp_path / "features", PRESET)
    store._reading += 1  # a read in flight on another thread
    store.close()
    assert store._fd >= 0  # still open for it: a closed fd number could be reused by now
    store._reading -= 1
    store.close()
    assert store._fd < 0
    with pytest.raises(FeatureFileError, match="read after close"):
        store.read(0)


def test_open_refuses_what_it_cannot_serve(rng: np.random.Generator, tmp_path: Path) -> None:
    d = tmp_path / "t" / "features"
    with pytest.raises(FeatureFileError, match="no published features"):
        FeatureStore.open(d)
    (tmp_path / "t" / "features.h5").parent.mkdir(parents=True)
    (tmp_path / "t" / "features.h5").write_bytes(b"")
    with pytest.raises(FeaturesNotConverted, match="credloc build-map"):
        FeatureStore.open(d)
    w = writer(d, ["a", "b"])
    write_all(w, [feats(rng, 5), feats(rng, 6)])
    meta = w.publish()
    with pytest.raises(FeatureFileError, match="preset 'xfeat-1024', not 'sift-clahe'"):
        FeatureStore.open(d, "sift-clahe")
    with pytest.raises(FeatureFileError, match="image ids differ"):
        FeatureStore.open(d, PRESET, ["a", "c"])
    data = d / meta["data"]
    os.truncate(data, data.stat().st_size - 16)
    with pytest.raises(FeatureFileError, match="truncated"):
        FeatureStore.open(d)
    newer = {**meta, "format_version": LAYOUT_FORMAT_VERSION + 1}
    (d / LAYOUT_FILE).write_text(json.dumps(newer))
    with pytest.raises(FeatureFileError, match="newer"):
        FeatureStore.open(d)


def test_cache_is_bounded_in_bytes_and_least_recently_used(rng: np.random.Generator) -> None:
    items = [feats(rng, 10) for _ in range(4)]
    size = items[0].keypoints.nbytes + items[0].descriptors.nbytes + items[0].scores.nbytes
    cache = FeatureCache(3 * size)
    loads: list[int] = []

    def get(k: int) -> LocalFeatureSet:
        return cache.get(k, lambda: loads.append(k) or items[k])

    for k in (0, 1, 2, 0, 3, 0, 1):  # 3 evicts 1 (0 was used since), 1 comes back
        assert get(k) is items[k]
    assert loads == [0, 1, 2, 3, 1]
    s = cache.stats()
    assert (s.hits, s.misses, s.entries) == (2, 5, 3) and s.bytes <= 3 * size
    off = FeatureCache(0)
    off.get(0, lambda: items[0])
    assert off.stats().entries == 0
