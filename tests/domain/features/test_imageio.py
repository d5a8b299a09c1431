"""Decoding untrusted bytes and normalising to the working image (app/domain/imageio.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.domain import imageio
from app.domain.errors import DecompressionBomb, ImageDecodeError, ImageTooLarge
from app.domain.imageio import ImageLimits, decode_image, load_image, normalize_image, read_header
from tests.helpers import encode, png_declaring


@pytest.fixture
def scene(rng: np.random.Generator) -> np.ndarray:
    """A 480x720 colour image with structure (blurred noise)."""
    img = rng.integers(0, 255, (480, 720, 3), dtype=np.uint8)
    return cv2.GaussianBlur(img, (7, 7), 2)


@pytest.mark.parametrize(
    ("shape", "dtype", "ext"),
    [((480, 720, 3), np.uint8, ".jpg"), ((480, 720), np.uint8, ".png"),
     ((300, 200), np.uint16, ".png"), ((1200, 1600, 3), np.uint8, ".jpg"),
     ((100, 160), np.uint8, ".bmp")],
    ids=["jpeg-colour", "png-grey", "png-16bit", "jpeg-large", "bmp-small"],
)  # fmt: skip
def test_any_image_normalises_to_the_working_resolution(
    rng: np.random.Generator, shape: tuple[int, ...], dtype: type, ext: str
) -> None:
    peak = 4095 if dtype == np.uint16 else 255  # 12-bit data in a 16-bit container
    img = cv2.GaussianBlur(rng.integers(0, peak, shape).astype(dtype), (5, 5), 1)
    out = load_image(encode(img, ext), long_side=640)
    assert out.dtype == np.float32 and out.ndim == 2
    assert max(out.shape) == 640
    assert out.shape[0] / out.shape[1] == pytest.approx(shape[0] / shape[1], rel=0.01)
    assert 0.0 <= out.min() and out.max() <= 1.0
    assert out.max() > 0.5  # 16-bit data is stretched, not left near black


def test_sixteen_bit_png_keeps_its_depth(rng: np.random.Generator) -> None:
    img = rng.integers(0, 60000, (64, 80)).astype(np.uint16)
    decoded = decode_image(encode(img))
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, img)


def test_grey_and_colour_versions_normalise_alike(scene: np.ndarray) -> None:
    grey = cv2.cvtColor(scene, cv2.COLOR_BGR2GRAY)
    a = normalize_image(decode_image(encode(scene)))
    b = normalize_image(decode_image(encode(grey)))
    assert np.abs(a - b).max() < 2.0 / 255.0


def test_jpeg_reduced_decoding_keeps_at_least_the_working_size(rng: np.random.Generator) -> None:
    img = rng.integers(0, 255, (1500, 2600), dtype=np.uint8)
    reduced = decode_image(encode(img, ".jpg"), grayscale=True, reduce_to=640)
    assert 640 <= max(reduced.shape) < 2600
    assert max(normalize_image(reduced, 640).shape) == 640


@pytest.mark.parametrize(
    "data", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40],
    ids=["zero-bytes", "text", "broken-png"],
)  # fmt: skip
def test_undecodable_bytes_raise_image_decode_error(data: bytes) -> None:
    with pytest.raises(ImageDecodeError):
        decode_image(data)


def test_unknown_bytes_are_named_not_the_buffer_object() -> None:
    """PIL's message names its in-memory buffer (``<_io.BytesIO object at 0x...>``),
    which tells a client nothing; the error shows the first bytes instead."""
    with pytest.raises(ImageDecodeError) as info:
        decode_image(b"definitely not an image")
    assert "BytesIO" not in str(info.value)
    assert "b'definitely not a'" in str(info.value)


def test_truncated_jpeg_is_a_decode_error(scene: np.ndarray) -> None:
    data = encode(scene, ".jpg")
    with pytest.raises(ImageDecodeError):
        decode_image(data[:200])


def test_image_over_the_pixel_limit_is_too_large(rng: np.random.Generator) -> None:
    noise = rng.integers(0, 255, (200, 300), dtype=np.uint8)  # incompressible: not a bomb
    with pytest.raises(ImageTooLarge) as info:
        decode_image(encode(noise), ImageLimits(max_pixels=50_000))
    assert not isinstance(info.value, DecompressionBomb)
    assert info.value.code == "image_too_large"


def test_side_and_byte_limits() -> None:
    data = encode(np.zeros((10, 400), np.uint8))
    with pytest.raises(ImageTooLarge):
        decode_image(data, ImageLimits(max_side=300))
    with pytest.raises(ImageTooLarge):
        decode_image(data, ImageLimits(max_bytes=len(data) - 1))


@pytest.mark.parametrize("side", [8_000, 100_000], ids=["64MP", "10GP"])
def test_decompression_bomb_is_refused_before_decoding(
    side: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_decode(*args: object) -> None:
        raise AssertionError("pixels must not be decoded for a bomb")

    monkeypatch.setattr(imageio.cv2, "imdecode", no_decode)
    bomb = png_declaring(side, side)
    assert len(bomb) < 200
    with pytest.raises(DecompressionBomb) as info:
        decode_image(bomb)
    assert isinstance(info.value, ImageTooLarge)  # the API may map both to one status
    assert info.value.code == "decompression_bomb"


def test_header_is_read_without_pixels() -> None:
    h = read_header(png_declaring(640, 480))
    assert (h.width, h.height, h.format) == (640, 480, "PNG")


def test_normalize_upscales_small_images_and_accepts_float() -> None:
    small = np.linspace(0, 1, 32 * 48, dtype=np.float32).reshape(32, 48)
    out = normalize_image(small, 640)
    assert out.shape == (427, 640)
    assert out.min() >= 0.0 and out.max() <= 1.0
