"""Texture atlas: what is sampled is what was generated; textures are seeded and unique."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.sim.facades import facade_texture
from app.sim.textures import TextureAtlas, mip_pyramid


def _random_textures(rng: np.random.Generator) -> list[np.ndarray]:
    sizes = [(40, 64), (17, 33), (128, 8), (5, 7)]
    return [rng.integers(0, 127, (h, w, 4), dtype=np.uint8) for h, w in sizes]


def test_atlas_returns_the_texels_at_level_zero() -> None:
    textures = _random_textures(np.random.default_rng(0))
    atlas = TextureAtlas.build(textures, [10.0] * len(textures), atlas_width=128)
    for i, tex in enumerate(textures):
        h, w = tex.shape[:2]
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5  # texel centres
        n = uu.size
        mx, my = atlas.coords(np.full(n, i), np.zeros(n, np.int64), uu.ravel(), vv.ravel())
        got = cv2.remap(atlas.rgbs, mx.reshape(h, w), my.reshape(h, w), cv2.INTER_LINEAR)
        np.testing.assert_array_equal(got[..., :3], tex[..., :3])
        np.testing.assert_array_equal(got[..., 3], np.minimum(tex[..., 3].astype(int) * 2, 255))


def test_u_wraps_across_the_border() -> None:
    tex = np.zeros((4, 6, 4), np.uint8)
    tex[:, 0, 0], tex[:, -1, 0] = 100, 50
    atlas = TextureAtlas.build([tex], [1.0])
    mx, my = atlas.coords(
        np.zeros(1, np.int64), np.zeros(1, np.int64), np.array([6.0]), np.array([2.0])
    )
    got = cv2.remap(atlas.rgbs, mx.reshape(1, 1), my.reshape(1, 1), cv2.INTER_LINEAR)
    assert abs(int(got[0, 0, 0]) - 75) <= 1  # halfway between the last and the first column


def test_mip_pyramid_halves_down_to_two_texels() -> None:
    levels = mip_pyramid(np.zeros((64, 40, 4), np.uint8))
    assert [lv.shape[:2] for lv in levels] == [(64, 40), (32, 20), (16, 10), (8, 5), (4, 3)]


@pytest.mark.parametrize("shop", [True, False], ids=["shop", "house"])
def test_facades_are_seeded_and_unique(shop: bool) -> None:
    a = facade_texture(np.random.default_rng(1), 12.0, 9.0, 32.0, shop)
    b = facade_texture(np.random.default_rng(1), 12.0, 9.0, 32.0, shop)
    c = facade_texture(np.random.default_rng(2), 12.0, 9.0, 32.0, shop)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (288, 384, 4)
    assert np.mean(np.abs(a[..., :3].astype(int) - c[..., :3])) > 10
