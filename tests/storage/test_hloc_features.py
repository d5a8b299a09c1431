"""hloc's features.h5: conversion into the serving layout and export back out."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from app.storage.feature_writer import FeatureStoreWriter
from app.storage.features import FeatureFileError, FeatureStore
from app.storage.hloc_features import (
    HLOC_FORMAT_VERSION,
    export_hloc,
    file_preset,
    import_hloc,
    iter_hloc,
    list_image_ids,
    write_hloc,
)
from tests.storage.test_features import assert_same, feats

PRESET = "xfeat-1024"


def test_convert_then_export_round_trips(rng: np.random.Generator, tmp_path: Path) -> None:
    ids = ["a", "seq/b", "c", "d", "e"]
    items = {k: feats(rng, 20 + i) for i, k in enumerate(ids)}
    h5 = tmp_path / "features.h5"
    assert write_hloc(h5, PRESET, items.items()) == 5
    with h5py.File(h5) as f:
        g = f["seq/b"]
        assert set(g) == {"keypoints", "descriptors", "scores", "image_size"}
        assert g["descriptors"].dtype == np.float16 and g["keypoints"].dtype == np.float32
        assert f.attrs["format_version"] == HLOC_FORMAT_VERSION
    assert sorted(list_image_ids(h5)) == sorted(ids) and file_preset(h5) == PRESET
    table = ["e", "a", "seq/b", "new", "c", "d"]  # table order; "new" was never extracted
    w = FeatureStoreWriter(tmp_path / "features", PRESET, np.float16, table)
    assert import_hloc(h5, w, chunk=2) == 5
    assert w.todo_rows().tolist() == [3] and import_hloc(h5, w) == 0  # a rerun copies nothing
    w.write_chunk([3], [feats(rng, 4)])
    w.publish()
    out = tmp_path / "export" / "features.h5"
    with FeatureStore.open(tmp_path / "features", PRESET, table) as store:
        for r, k in enumerate(table):
            if k != "new":
                assert_same(store.read(r), items[k])
        assert export_hloc(store, out) == 6
    for k, f in iter_hloc(out, ids, preset=PRESET):
        assert_same(f, items[k])


def test_foreign_or_newer_files_are_refused(rng: np.random.Generator, tmp_path: Path) -> None:
    h5 = tmp_path / "features.h5"
    write_hloc(h5, PRESET, [("a", feats(rng, 5))])
    w = FeatureStoreWriter(tmp_path / "features", "sift-clahe", np.float16, ["a"])
    with pytest.raises(FeatureFileError, match="preset 'xfeat-1024', not 'sift-clahe'"):
        import_hloc(h5, w)
    with h5py.File(h5, "a") as f:
        f.attrs["format_version"] = HLOC_FORMAT_VERSION + 1
    with pytest.raises(FeatureFileError, match="newer"):
        list(iter_hloc(h5, ["a"]))
    with pytest.raises(FeatureFileError, match="cannot open"):
        list_image_ids(tmp_path / "nope.h5")
