"""The paper's image corruptions, and the choice of which frames of a route get them.

The paper corrupts the frames along a few stretches of the route (about 5 % of the
frames) with a strong average blur (kernel 80) or salt-and-pepper noise (half the
pixels set to 0 or 255), to test that the error model and the filter notice the
measurements going bad. :func:`choose_segments` picks the stretches,
:func:`corrupt_frames` applies a corruption to exactly those frames.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np
import numpy.typing as npt

BLUR_KERNEL = 80
SALT_PEPPER_AMOUNT = 0.5


def average_blur(image: np.ndarray, kernel: int = BLUR_KERNEL) -> np.ndarray:
    """Box blur with a ``kernel`` x ``kernel`` window (``cv2.blur``), shape kept."""
    return cv2.blur(image, (kernel, kernel))


def salt_and_pepper(
    image: np.ndarray, amount: float = SALT_PEPPER_AMOUNT, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Set a fraction ``amount`` of the pixels (all channels) to 0 or 255, half each."""
    rng = np.random.default_rng(0) if rng is None else rng
    out = image.copy()
    h, w = image.shape[:2]
    hit = rng.random((h, w)) < amount
    salt = rng.random((h, w)) < 0.5
    out[hit & salt] = 255
    out[hit & ~salt] = 0
    return out


CORRUPTIONS: dict[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]] = {
    "blur": lambda img, rng: average_blur(img),
    "salt_pepper": lambda img, rng: salt_and_pepper(img, rng=rng),
}


def choose_segments(
    n_frames: int, fraction: float = 0.05, n_segments: int = 3, seed: int = 0
) -> npt.NDArray[np.int64]:
    """Sorted indices of the frames along ``n_segments`` contiguous, separate stretches.

    The stretches hold ``round(fraction * n_frames)`` frames in total (at least one
    per stretch), split as evenly as possible, at random places with at least one
    untouched frame between two stretches.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    total = max(n_segments, int(round(fraction * n_frames)))
    free = n_frames - total - (n_segments - 1)  # frames left after the mandatory gaps
    if n_segments < 1 or free < 0:
        raise ValueError(f"cannot fit {n_segments} segments of {total} frames in {n_frames}")
    rng = np.random.default_rng([seed, 31])
    lengths = np.full(n_segments, total // n_segments)
    lengths[: total % n_segments] += 1
    # split the free frames into n_segments + 1 gaps: before, between (plus one), after
    cuts = np.sort(rng.integers(0, free + 1, n_segments))
    gaps = np.diff(np.concatenate([[0], cuts]))
    starts = np.cumsum(gaps + np.concatenate([[0], lengths[:-1] + 1]))
    return np.concatenate(
        [np.arange(a, a + n) for a, n in zip(starts, lengths, strict=True)]
    ).astype(np.int64)


def corrupt_frames(
    images: Sequence[np.ndarray], indices: npt.ArrayLike, kind: str, seed: int = 0
) -> list[np.ndarray]:
    """A new list in which the frames at ``indices`` are corrupted with ``kind``.

    ``kind`` is ``"blur"`` or ``"salt_pepper"``; every other frame is passed through
    untouched (the same array). Noise for frame ``i`` is seeded by ``(seed, i)``.
    """
    if kind not in CORRUPTIONS:
        raise ValueError(f"unknown corruption {kind!r}; known: {sorted(CORRUPTIONS)}")
    chosen = {int(i) for i in np.asarray(indices).reshape(-1)}
    bad = [i for i in chosen if not 0 <= i < len(images)]
    if bad:
        raise IndexError(f"frame indices out of range: {sorted(bad)[:5]}")
    apply = CORRUPTIONS[kind]
    return [
        apply(img, np.random.default_rng([seed, i])) if i in chosen else img
        for i, img in enumerate(images)
    ]
