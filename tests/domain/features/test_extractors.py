"""XFeat and SIFT adapters behind the LocalFeatures protocol, and the named presets."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from app.domain.features import FEATURE_PRESETS, LocalFeatures, get_preset, make_extractor
from app.domain.features.sift import SiftLocalFeatures, root_sift
from app.domain.features.xfeat import XFeatLocalFeatures


def textured(rng: np.random.Generator, h: int = 360, w: int = 640) -> np.ndarray:
    """A float32 grey scene of random rectangles and blobs, values in [0, 1]."""
    img = np.full((h, w), 0.5, np.float32)
    for _ in range(120):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        a, b = int(rng.integers(4, 40)), int(rng.integers(4, 40))
        val = float(rng.random())
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + a, y + b), val, -1)
        else:
            cv2.circle(img, (x, y), a // 2, val, -1)
    return cv2.GaussianBlur(img, (3, 3), 0.8)


@pytest.fixture(scope="module")
def xfeat() -> XFeatLocalFeatures:
    return XFeatLocalFeatures(max_keypoints=1024)


def _check_feature_set(feats, image: np.ndarray, k: int, dim: int) -> None:
    h, w = image.shape
    assert 0 < len(feats) <= k
    assert feats.descriptors.shape == (len(feats), dim)
    np.testing.assert_allclose(np.linalg.norm(feats.descriptors, axis=1), 1.0, atol=1e-3)
    assert np.all(np.diff(feats.scores) <= 1e-6), "rows must be sorted best first"
    assert feats.keypoints[:, 0].min() >= 0 and feats.keypoints[:, 0].max() <= w
    assert feats.keypoints[:, 1].min() >= 0 and feats.keypoints[:, 1].max() <= h
    assert tuple(feats.image_size) == (w, h)


def test_presets_are_named_and_complete() -> None:
    assert {"xfeat-1024", "sift-clahe"} <= set(FEATURE_PRESETS)
    p = get_preset("xfeat-1024")
    assert (p.extractor, p.max_keypoints, p.long_side, p.descriptor_dtype) == (
        "xfeat", 1024, 640, "float16")  # fmt: skip
    assert get_preset("sift-clahe").extractor == "sift"
    with pytest.raises(KeyError, match="known presets"):
        get_preset("superpoint-9000")


@pytest.mark.parametrize("name", ["xfeat-1024", "sift-clahe"])
def test_make_extractor_gives_the_protocol(name: str) -> None:
    ex = make_extractor(name)
    assert isinstance(ex, LocalFeatures)
    assert ex.max_keypoints == get_preset(name).max_keypoints


def test_xfeat_loads_quietly_on_cpu(capsys: pytest.CaptureFixture[str]) -> None:
    ex = XFeatLocalFeatures(max_keypoints=256)
    assert capsys.readouterr().out == ""
    assert next(ex._model.net.parameters()).device.type == "cpu"


def test_xfeat_features(xfeat: XFeatLocalFeatures, rng: np.random.Generator) -> None:
    image = textured(rng)
    _check_feature_set(xfeat.extract(image), image, 1024, 64)


def test_xfeat_fewer_keypoints_are_a_prefix(
    xfeat: XFeatLocalFeatures, rng: np.random.Generator
) -> None:
    """A query cut to k keypoints equals the stored map features' first k rows."""
    image = textured(rng)
    full, small = xfeat.extract(image, 1024), xfeat.extract(image, 300)
    np.testing.assert_allclose(small.keypoints, full.keypoints[:300])
    np.testing.assert_allclose(small.descriptors, full.descriptors[:300], atol=1e-6)


def test_xfeat_dense_grid_comes_from_the_same_forward_pass(
    xfeat: XFeatLocalFeatures, rng: np.random.Generator
) -> None:
    image = textured(rng)  # 360 x 640 -> XFeat crops to 352 x 640 -> 44 x 80 cells
    feats = xfeat.extract(image, 512, dense=True)
    assert feats.dense is not None and feats.dense.shape == (44 * 80, 64)
    np.testing.assert_allclose(np.linalg.norm(feats.dense, axis=1), 1.0, atol=1e-4)
    upstream = xfeat._model.detectAndCompute(torch.from_numpy(image)[None, None], top_k=512)[0]
    np.testing.assert_array_equal(feats.descriptors, upstream["descriptors"].numpy())
    assert xfeat.extract(image, 512).dense is None


@pytest.mark.parametrize("shape", [(20, 640), (10, 10)], ids=["thin", "tiny"])
def test_xfeat_tiny_images_give_no_keypoints(
    xfeat: XFeatLocalFeatures, shape: tuple[int, int]
) -> None:
    feats = xfeat.extract(np.zeros(shape, np.float32))
    assert len(feats) == 0 and feats.descriptors.shape == (0, 64)


def test_xfeat_blank_image_gives_no_keypoints(xfeat: XFeatLocalFeatures) -> None:
    assert len(xfeat.extract(np.full((360, 640), 0.5, np.float32))) == 0


def test_sift_clahe_features(rng: np.random.Generator) -> None:
    image = textured(rng)
    ex = SiftLocalFeatures(max_keypoints=400)
    _check_feature_set(ex.extract(image), image, 400, 128)
    assert not ex.has_dense and ex.extract(image, dense=True).dense is None


def test_sift_clahe_finds_points_in_dark_images(rng: np.random.Generator) -> None:
    dark = textured(rng) * 0.06  # a night-like image: 15 grey levels
    assert len(SiftLocalFeatures(max_keypoints=400).extract(dark)) > 50


def test_root_sift_is_unit_norm(rng: np.random.Generator) -> None:
    d = root_sift(rng.integers(0, 255, (50, 128)).astype(np.float32))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
