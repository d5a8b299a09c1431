"""The paper's corruptions touch exactly the chosen ~5 % of frames, along contiguous stretches."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.sim.corruptions import average_blur, choose_segments, corrupt_frames, salt_and_pepper


@pytest.mark.parametrize(
    ("n_frames", "n_segments"),
    [(300, 3), (1750, 3), (1000, 5), (60, 1)],
    ids=["demo-3", "paper-3", "1000-5", "short-1"],
)
def test_segments_hold_five_percent_in_separate_runs(n_frames: int, n_segments: int) -> None:
    idx = choose_segments(n_frames, fraction=0.05, n_segments=n_segments, seed=4)
    assert abs(len(idx) - 0.05 * n_frames) <= 1
    assert np.all(np.diff(idx) > 0) and idx.min() >= 0 and idx.max() < n_frames
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    assert len(runs) == n_segments
    assert max(len(r) for r in runs) - min(len(r) for r in runs) <= 1


def test_segments_are_seeded() -> None:
    a, b, c = (choose_segments(500, seed=s) for s in (1, 1, 2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("kind", ["blur", "salt_pepper"], ids=["blur", "salt_pepper"])
def test_only_the_chosen_frames_change(kind: str) -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(40)]
    originals = [f.copy() for f in frames]
    chosen = choose_segments(len(frames), n_segments=2, seed=0)
    out = corrupt_frames(frames, chosen, kind, seed=3)
    for i, (before, after) in enumerate(zip(originals, out, strict=True)):
        if i in set(chosen.tolist()):
            assert not np.array_equal(before, after)
        else:
            np.testing.assert_array_equal(before, after)
    for before, now in zip(originals, frames, strict=True):
        np.testing.assert_array_equal(before, now)  # the input is never modified
    again = corrupt_frames(frames, chosen, kind, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(out, again, strict=True))


def test_blur_is_an_80_pixel_box_filter() -> None:
    img = np.random.default_rng(1).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    np.testing.assert_array_equal(average_blur(img), cv2.blur(img, (80, 80)))


def test_salt_and_pepper_hits_half_the_pixels_with_0_or_255() -> None:
    img = np.full((200, 300, 3), 128, dtype=np.uint8)
    out = salt_and_pepper(img, rng=np.random.default_rng(2))
    hit = np.any(out != 128, axis=2)
    assert abs(hit.mean() - 0.5) < 0.01
    assert set(np.unique(out[hit])) == {0, 255}
    assert abs((out[hit][:, 0] == 255).mean() - 0.5) < 0.02


def test_unknown_kind_and_bad_indices_are_refused() -> None:
    frames = [np.zeros((4, 4, 3), np.uint8)] * 3
    with pytest.raises(ValueError, match="unknown corruption"):
        corrupt_frames(frames, [0], "fog")
    with pytest.raises(IndexError):
        corrupt_frames(frames, [5], "blur")
