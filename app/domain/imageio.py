"""Image decoding and normalisation: untrusted bytes in, one working image out.

Every image that reaches a feature extractor — map images at build time, queries at
serving time — goes through the same two steps, so map and query features are
computed on comparable pixels:

1. :func:`decode_image` checks the declared header dimensions against
   :class:`ImageLimits` *before* any pixel is decoded (a decompression bomb is
   rejected without allocating its pixels), then decodes.
2. :func:`normalize_image` turns grey or colour, 8- or 16-bit (or float) pixels into a
   float32 grey image in [0, 1] whose long side is the working resolution.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import numpy.typing as npt
from PIL import Image, UnidentifiedImageError

from app.domain.errors import DecompressionBomb, ImageDecodeError, ImageTooLarge

DEFAULT_LONG_SIDE = 640
_REDUCED_GREY = {2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
                 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}  # fmt: skip


@dataclass(frozen=True, slots=True)
class ImageLimits:
    """What an accepted image may be.

    ``bomb_ratio`` separates the two refusals for images over ``max_pixels``: a file
    that declares more than ``bomb_ratio`` pixels per byte of encoded data is a
    :class:`DecompressionBomb` (real photographs run 1-10 pixels per byte; blank or
    crafted files run thousands), anything else over the limit is
    :class:`ImageTooLarge`.
    """

    max_bytes: int = 32 * 1024 * 1024
    max_pixels: int = 40_000_000
    max_side: int = 16_384
    bomb_ratio: float = 100.0

    def __post_init__(self) -> None:
        if min(self.max_bytes, self.max_pixels, self.max_side) <= 0 or self.bomb_ratio <= 0:
            raise ValueError(f"image limits must be positive, got {self}")


@dataclass(frozen=True, slots=True)
class ImageHeader:
    """Declared image geometry read from the header: width, height, format, mode."""

    width: int
    height: int
    format: str
    mode: str

    @property
    def pixels(self) -> int:
        return self.width * self.height


def read_header(data: bytes, limits: ImageLimits | None = None) -> ImageHeader:
    """Read and check the header of encoded image bytes without decoding pixels.

    Raises
    ------
    ImageDecodeError
        Empty, unidentifiable or zero-sized image.
    ImageTooLarge, DecompressionBomb
        Encoded size, a side or the pixel count over ``limits``.
    """
    limits = limits or ImageLimits()
    if not data:
        raise ImageDecodeError("empty image: zero bytes received")
    if len(data) > limits.max_bytes:
        raise ImageTooLarge(
            f"image file is {len(data)} bytes, over the limit of {limits.max_bytes}",
            {"bytes": len(data), "max_bytes": limits.max_bytes},
        )
    try:
        # PIL's open only parses the header; its own bomb check is replaced by ours
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                header = ImageHeader(int(im.width), int(im.height), str(im.format), str(im.mode))
    except Image.DecompressionBombError as exc:
        raise DecompressionBomb(f"image declares too many pixels ({exc})") from exc
    except UnidentifiedImageError as exc:  # its text names PIL's in-memory buffer object
        raise ImageDecodeError(
            f"not a decodable image: no known image format in the first {min(len(data), 16)} "
            f"bytes ({data[:16]!r})"
        ) from exc
    except (OSError, ValueError, SyntaxError) as exc:
        raise ImageDecodeError(f"not a decodable image ({exc})") from exc
    _check_header(header, len(data), limits)
    return header


def _check_header(h: ImageHeader, n_bytes: int, limits: ImageLimits) -> None:
    detail = {"width": h.width, "height": h.height, "bytes": n_bytes}
    if h.width <= 0 or h.height <= 0:
        raise ImageDecodeError(f"image declares an empty size {h.width}x{h.height}", detail)
    if h.pixels > limits.max_pixels and h.pixels > limits.bomb_ratio * n_bytes:
        raise DecompressionBomb(
            f"a {n_bytes}-byte file declares {h.width}x{h.height} pixels "
            f"(over {limits.max_pixels} and {h.pixels / n_bytes:.0f} pixels per byte)",
            detail,
        )
    if h.pixels > limits.max_pixels or max(h.width, h.height) > limits.max_side:
        raise ImageTooLarge(
            f"image is {h.width}x{h.height}; limits are {limits.max_pixels} pixels "
            f"and {limits.max_side} px per side",
            detail,
        )


def decode_image(
    data: bytes,
    limits: ImageLimits | None = None,
    *,
    grayscale: bool = False,
    reduce_to: int | None = None,
) -> npt.NDArray[np.generic]:
    """Decode encoded image bytes after checking the header against ``limits``.

    Parameters
    ----------
    data
        Encoded image (JPEG, PNG, TIFF, BMP, WebP, PNM, ...).
    limits
        Size limits; :class:`ImageLimits` defaults when None.
    grayscale
        Decode straight to one channel (faster; all extractors work on grey).
    reduce_to
        With ``grayscale``, a JPEG at least twice this long side is decoded at 1/2,
        1/4 or 1/8 scale by the JPEG decoder itself (the result's long side stays
        >= ``reduce_to``), which saves most of the decode time of large photos.

    Returns
    -------
    ndarray
        (H, W) grey or (H, W, C) BGR(A), dtype uint8 or uint16 as stored.
    """
    header = read_header(data, limits)
    flags = cv2.IMREAD_ANYDEPTH | (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_ANYCOLOR)
    factor = _reduction(header, reduce_to) if grayscale else 1
    if factor > 1:
        flags = _REDUCED_GREY[factor]
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img: npt.NDArray[np.generic] | None = cv2.imdecode(buf, flags)
    except cv2.error as exc:
        raise ImageDecodeError(f"{header.format} image could not be decoded ({exc})") from exc
    if img is None:
        img = _decode_with_pil(data, header, grayscale)
    if img.size == 0:
        raise ImageDecodeError(f"{header.format} image decoded to no pixels")
    return img


def _reduction(header: ImageHeader, reduce_to: int | None) -> int:
    if reduce_to is None or header.format != "JPEG" or header.mode not in ("L", "RGB", "YCbCr"):
        return 1
    long_side = max(header.width, header.height)
    factor = 1
    while factor < 8 and long_side >= 2 * factor * reduce_to:
        factor *= 2
    return factor


def _decode_with_pil(data: bytes, header: ImageHeader, grayscale: bool) -> npt.NDArray[np.generic]:
    # the fallback for formats OpenCV was built without (e.g. some TIFF/WebP variants)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                    arr = np.asarray(im, dtype=np.float64).clip(0, 65535).astype(np.uint16)
                else:
                    arr = np.asarray(im.convert("L" if grayscale else "RGB"))
    except (OSError, ValueError, SyntaxError) as exc:
        raise ImageDecodeError(f"{header.format} image could not be decoded ({exc})") from exc
    if arr.ndim == 3 and not grayscale:
        arr = arr[..., ::-1].copy()  # RGB -> BGR, the convention of the OpenCV path
    return arr


def to_gray_float(img: npt.NDArray[np.generic]) -> npt.NDArray[np.float32]:
    """(H, W) or (H, W, C) integer/float pixels -> (H, W) float32 grey in [0, 1].

    8-bit divides by 255. 16-bit is stretched by its own maximum because 16-bit
    sources often hold 10-14 bit data; extractors are contrast-normalised anyway
    (XFeat instance-norms, SIFT equalises) so a per-image gain is harmless.
    """
    arr = np.asarray(img)
    if arr.ndim == 3:
        if arr.shape[2] == 1:
            arr = arr[..., 0]
        else:
            code = cv2.COLOR_BGRA2GRAY if arr.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            arr = cv2.cvtColor(np.ascontiguousarray(arr[..., : min(arr.shape[2], 4)]), code)
    if arr.ndim != 2:
        raise ImageDecodeError(f"image must be (H, W) or (H, W, C), got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) * np.float32(1.0 / 255.0)
    if np.issubdtype(arr.dtype, np.integer):
        peak = float(arr.max()) if arr.size else 0.0
        return arr.astype(np.float32) / np.float32(max(peak, 1.0))
    out = np.nan_to_num(arr.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(out, 0.0, 1.0) if out.max(initial=0.0) <= 1.0 else out / out.max()


def normalize_image(
    img: npt.NDArray[np.generic], long_side: int = DEFAULT_LONG_SIDE
) -> npt.NDArray[np.float32]:
    """Any decoded image -> float32 grey (H', W') in [0, 1] with max(H', W') == long_side.

    Downscaling uses area averaging (no aliasing), upscaling bilinear. The aspect
    ratio is kept; the short side is rounded to the nearest pixel (at least 1).
    """
    if long_side <= 0:
        raise ValueError(f"long_side must be positive, got {long_side}")
    grey = to_gray_float(img)
    h, w = grey.shape
    scale = long_side / max(h, w)
    if scale == 1.0:
        return np.ascontiguousarray(grey)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    resized = cv2.resize(grey, size, interpolation=interp)
    return cast(npt.NDArray[np.float32], resized)  # resize keeps grey's float32


def load_image(
    data: bytes, long_side: int = DEFAULT_LONG_SIDE, limits: ImageLimits | None = None
) -> npt.NDArray[np.float32]:
    """Decode and normalise in one call: the path every map image and query takes."""
    return normalize_image(
        decode_image(data, limits, grayscale=True, reduce_to=long_side), long_side
    )
