"""hloc-layout HDF5 features: round trip, resumable writes, presets, padded loading."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from app.domain.features.base import LocalFeatureSet
from app.storage.features import (
    FEATURES_FORMAT_VERSION,
    FeatureFileError,
    FeatureFileWriter,
    file_preset,
    iter_features,
    list_image_ids,
    load_padded,
    partial_path,
    read_features,
)


def feats(rng: np.random.Generator, n: int, dim: int = 64) -> LocalFeatureSet:
    d = rng.standard_normal((n, dim)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return LocalFeatureSet(rng.uniform(0, 600, (n, 2)), d, np.sort(rng.random(n))[::-1],
                           np.array([640, 360]))  # fmt: skip


def write(path: Path, items: dict[str, LocalFeatureSet], commit: bool = True) -> None:
    with FeatureFileWriter(path, "xfeat-1024", np.float16, flush_every=2) as w:
        for k, f in items.items():
            w.write(k, f)
        if commit:
            w.commit()


def test_round_trip_in_hloc_layout(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "features.h5"
    items = {"img0": feats(rng, 100), "seq/img1": feats(rng, 7)}
    write(path, items)
    with h5py.File(path) as f:
        g = f["img0"]
        assert set(g) == {"keypoints", "descriptors", "scores", "image_size"}
        assert g["descriptors"].dtype == np.float16 and g["keypoints"].dtype == np.float32
        assert g["image_size"][()].tolist() == [640, 360]
        assert f.attrs["format_version"] == FEATURES_FORMAT_VERSION
    assert sorted(list_image_ids(path)) == ["img0", "seq/img1"]
    assert file_preset(path) == "xfeat-1024"
    back = read_features(path, "img0")
    np.testing.assert_array_equal(back.keypoints, items["img0"].keypoints)
    np.testing.assert_allclose(back.descriptors, items["img0"].descriptors, atol=1e-3)
    assert [k for k, _ in iter_features(path, ["seq/img1", "img0"])] == ["seq/img1", "img0"]


def test_interrupted_writes_resume(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "features.h5"
    write(path, {"a": feats(rng, 10), "b": feats(rng, 10)}, commit=False)
    assert not path.exists() and partial_path(path).exists()
    with FeatureFileWriter(path, "xfeat-1024", np.float16) as w:
        assert w.done_ids() == {"a", "b"}
        w.write("c", feats(rng, 10))
        w.commit()
    assert sorted(list_image_ids(path)) == ["a", "b", "c"]
    assert not partial_path(path).exists()


def test_a_broken_partial_file_starts_over(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "features.h5"
    partial_path(path).write_bytes(b"\x89HDF\r\n\x1a\n killed mid-write")
    write(path, {"a": feats(rng, 5)})
    assert list_image_ids(path) == ["a"]


def test_presets_are_never_mixed(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "features.h5"
    write(path, {"a": feats(rng, 5)})
    with pytest.raises(FeatureFileError, match="preset 'xfeat-1024', not 'sift-clahe'"):
        with FeatureFileWriter(path, "sift-clahe", np.float16):
            pass
    with pytest.raises(FeatureFileError, match="preset"):
        load_padded(path, ["a"], 16, preset="sift-clahe")


def test_newer_format_is_refused(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "features.h5"
    write(path, {"a": feats(rng, 5)})
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = FEATURES_FORMAT_VERSION + 1
    with pytest.raises(FeatureFileError, match="newer"):
        load_padded(path, ["a"], 8)


def test_padded_loading(rng: np.random.Generator, tmp_path: Path) -> None:
    path = tmp_path / "features.h5"
    items = {"a": feats(rng, 30), "b": feats(rng, 5), "c": feats(rng, 0)}
    write(path, items)
    p = load_padded(path, ["b", "a", "c"], 20)
    assert p.descriptors.shape == (3, 20, 64) and p.keypoints.shape == (3, 20, 2)
    assert p.counts.tolist() == [5, 20, 0]
    assert np.all(p.descriptors[0, 5:] == 0) and np.all(p.descriptors[2] == 0)
    np.testing.assert_array_equal(p.keypoints[1], items["a"].keypoints[:20])  # best 20 kept
    assert p.image_sizes.tolist() == [[640, 360]] * 3
    with pytest.raises(FeatureFileError, match="no features for image 'zz'"):
        load_padded(path, ["a", "zz"], 20)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FeatureFileError, match="cannot open"):
        read_features(tmp_path / "nope.h5", "a")
