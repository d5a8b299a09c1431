"""Bins over the number of verified keypoint matches ``n_kpm``.

Bin ``i`` holds ``lower[i] <= n_kpm < lower[i + 1]``; the last bin is open above and
the first takes everything below its edge, so every ``n_kpm`` has a bin.

- :func:`fixed_width_binning`: the paper's 0-200, 200-400, ... (width configurable);
  empty bins are merged into a neighbour so every bin has data.
- :func:`adaptive_binning`: quantile edges, then bins with fewer than ``min_count``
  records are merged into their smaller neighbour until none is left.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.domain.error_model.base import check_header, format_header, reading

BINNING_KINDS = ("fixed", "adaptive", "custom")


@dataclass(frozen=True, slots=True)
class BinningConfig:
    """How to bin n_kpm.

    kind : "fixed" (width ``width``, at most ``max_bins`` bins, the last open) or
        "adaptive" (``n_bins`` quantile bins, each with at least ``min_count`` records)
    min_count : minimum records per bin, merging sparser bins into a neighbour;
        None means 50 for "adaptive" and 1 for "fixed" (only empty bins are merged:
        the paper's literal binning)
    """

    kind: str = "adaptive"
    width: float = 200.0
    max_bins: int | None = None
    n_bins: int = 8
    min_count: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("fixed", "adaptive"):
            raise ValueError(f"binning kind must be 'fixed' or 'adaptive', got {self.kind!r}")
        if (
            self.width <= 0
            or self.n_bins < 1
            or (self.min_count is not None and self.min_count < 1)
        ):
            raise ValueError("binning needs width > 0, n_bins >= 1, min_count >= 1")

    @property
    def effective_min_count(self) -> int:
        if self.min_count is not None:
            return self.min_count
        return 1 if self.kind == "fixed" else 50

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "width": self.width,
            "max_bins": self.max_bins,
            "n_bins": self.n_bins,
            "min_count": self.min_count,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BinningConfig:
        return cls(**d)


@dataclass(frozen=True, slots=True)
class NkpmBinning:
    """Strictly increasing lower edges (B,); bin i is ``[lower[i], lower[i+1])``."""

    lower: tuple[float, ...]
    kind: str = "custom"

    def __post_init__(self) -> None:
        lower = tuple(float(v) for v in self.lower)
        if not lower or not np.all(np.isfinite(lower)) or np.any(np.diff(lower) <= 0):
            raise ValueError(f"bin edges must be finite and strictly increasing, got {lower}")
        if self.kind not in BINNING_KINDS:
            raise ValueError(f"binning kind must be one of {BINNING_KINDS}, got {self.kind!r}")
        object.__setattr__(self, "lower", lower)

    @property
    def n_bins(self) -> int:
        return len(self.lower)

    def index(self, n_kpm: float) -> int:
        """Bin of one n_kpm; below the first edge -> 0, past the last -> the open bin."""
        return max(bisect.bisect_right(self.lower, n_kpm) - 1, 0)

    def indices(self, n_kpm: npt.ArrayLike) -> npt.NDArray[np.intp]:
        """Bins (N,) of an array of n_kpm."""
        idx = np.searchsorted(np.asarray(self.lower), np.asarray(n_kpm), side="right") - 1
        return np.maximum(idx, 0)

    def edges(self, i: int) -> tuple[float, float]:
        """``(lo, hi)`` of bin i; ``hi`` is inf for the last bin."""
        if not 0 <= i < self.n_bins:
            raise IndexError(f"bin {i} out of range 0..{self.n_bins - 1}")
        hi = self.lower[i + 1] if i + 1 < self.n_bins else float("inf")
        return self.lower[i], hi

    def counts(self, n_kpm: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Records per bin (B,)."""
        return np.bincount(self.indices(n_kpm), minlength=self.n_bins).astype(np.int64)

    def to_dict(self) -> dict[str, Any]:
        return {**format_header("binning"), "bin_kind": self.kind, "lower_edges": list(self.lower)}

    @classmethod
    def from_dict(cls, d: Any) -> NkpmBinning:
        check_header(d, "binning")
        with reading("binning"):
            return cls(tuple(d["lower_edges"]), d["bin_kind"])


def merge_sparse_bins(
    lower: Sequence[float], n_kpm: npt.ArrayLike, min_count: int
) -> tuple[float, ...]:
    """Merge bins with fewer than ``min_count`` records into a neighbour.

    Repeatedly takes the sparsest bin and merges it with its smaller neighbour (the
    lower-n_kpm one on a tie), so no bin ends below ``min_count`` unless only one bin
    is left. The first lower edge is kept, so the bins still cover everything.

    Returns
    -------
    lower : the surviving lower edges
    """
    edges = list(lower)
    counts = list(NkpmBinning(tuple(edges)).counts(n_kpm))
    while len(edges) > 1 and min(counts) < min_count:
        i = int(np.argmin(counts))
        if i == 0:
            j = 1
        elif i == len(edges) - 1:
            j = i - 1
        else:
            j = i - 1 if counts[i - 1] <= counts[i + 1] else i + 1
        keep, drop = min(i, j), max(i, j)
        counts[keep] += counts[drop]
        del counts[drop], edges[drop]
    return tuple(edges)


def fixed_width_binning(
    n_kpm: npt.ArrayLike, width: float = 200.0, max_bins: int | None = None, min_count: int = 1
) -> NkpmBinning:
    """Bins ``[0, w), [w, 2w), ...``, the last open from the last edge at or below max(n_kpm).

    ``max_bins`` caps the count (the last bin opens at ``(max_bins - 1) * width``);
    bins with fewer than ``min_count`` records are merged (see :func:`merge_sparse_bins`).
    """
    arr = np.asarray(n_kpm, dtype=np.float64)
    top = float(arr.max()) if arr.size else 0.0
    n = int(np.floor(max(top, 0.0) / width)) + 1
    if max_bins is not None:
        n = min(n, max_bins)
    lower = tuple(width * k for k in range(n))
    return NkpmBinning(merge_sparse_bins(lower, arr, min_count), "fixed")


def adaptive_binning(n_kpm: npt.ArrayLike, n_bins: int = 8, min_count: int = 50) -> NkpmBinning:
    """About ``n_bins`` equal-count bins, each with at least ``min_count`` records.

    Edges are the (k / n_bins)-quantiles, rounded up to integers (n_kpm is a count, so
    repeated values collapse edges rather than splitting a tie), then sparse bins are
    merged.
    """
    arr = np.asarray(n_kpm, dtype=np.float64)
    if arr.size == 0:
        return NkpmBinning((0.0,), "adaptive")
    qs = np.quantile(arr, np.arange(1, n_bins) / n_bins, method="higher")
    inner = np.unique(np.ceil(qs))
    lower = (0.0, *[float(v) for v in inner if v > 0.0])
    return NkpmBinning(merge_sparse_bins(lower, arr, min_count), "adaptive")


def make_binning(n_kpm: npt.ArrayLike, config: BinningConfig) -> NkpmBinning:
    """The binning ``config`` asks for, fitted to these n_kpm."""
    if config.kind == "fixed":
        return fixed_width_binning(n_kpm, config.width, config.max_bins, config.effective_min_count)
    return adaptive_binning(n_kpm, config.n_bins, config.effective_min_count)
