"""Named local-feature presets (hloc-style): one name fixes extractor and settings.

The map manifest records the preset name (``feature_preset``); a localizer opened on
that map builds the same extractor from it, so map and query features always agree.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from app.domain.features.base import LocalFeatures

DEFAULT_PRESET = "xfeat-1024"


@dataclass(frozen=True, slots=True)
class FeaturePreset:
    """Extractor choice and settings.

    Attributes
    ----------
    extractor : {"xfeat", "sift"}
    max_keypoints
        Keypoints per map image (what the map stores per image).
    query_max_keypoints
        Keypoints per query image; the matching cost is linear in it.
    long_side
        Working resolution: every image is resized so its long side is this.
    descriptor_dtype
        On-disk (and in-memory) descriptor type.
    match_threshold
        Cosine-similarity floor for a mutual-nearest-neighbour match.
    global_source : {"dense", "keypoints"}
        What VLAD aggregates: the extractor's dense descriptor grid (DenseVLAD,
        Torii et al. 2015) or the sparse keypoint descriptors.
    options
        Extractor keyword arguments.
    """

    name: str
    extractor: str
    max_keypoints: int
    query_max_keypoints: int
    long_side: int = 640
    descriptor_dtype: str = "float16"
    match_threshold: float = 0.8
    global_source: str = "dense"
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.global_source not in ("dense", "keypoints"):
            raise ValueError(
                f"global_source must be dense or keypoints, got {self.global_source!r}"
            )

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self.descriptor_dtype)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "extractor": self.extractor,
            "max_keypoints": self.max_keypoints,
            "query_max_keypoints": self.query_max_keypoints,
            "long_side": self.long_side,
            "descriptor_dtype": self.descriptor_dtype,
            "match_threshold": self.match_threshold,
            "global_source": self.global_source,
            "options": dict(self.options),
        }


def _presets(*items: FeaturePreset) -> Mapping[str, FeaturePreset]:
    return MappingProxyType({p.name: p for p in items})


FEATURE_PRESETS: Mapping[str, FeaturePreset] = _presets(
    # default: ~1024 keypoints per map image -> ~143 KB on disk per image (fp16). Dense
    # VLAD: +2-4 points of top-1 on Gardens Point over VLAD of the 1024 keypoints.
    FeaturePreset("xfeat-1024", "xfeat", 1024, 1024, match_threshold=0.82),
    # more keypoints: ~280 KB per image, over the 150 KB storage budget
    FeaturePreset("xfeat-2048", "xfeat", 2048, 2048, match_threshold=0.82),
    # fallback without learned weights; 512 RootSIFT keypoints keep it under 150 KB/image
    FeaturePreset(
        "sift-clahe",
        "sift",
        512,
        1024,
        match_threshold=0.9,
        global_source="keypoints",
        options={"clahe_clip": 2.0, "clahe_grid": 8, "contrast_threshold": 0.02},
    ),  # fmt: skip
)


def get_preset(name: str) -> FeaturePreset:
    """The preset called ``name``; a KeyError lists the known names."""
    try:
        return FEATURE_PRESETS[name]
    except KeyError:
        raise KeyError(
            f"unknown feature preset {name!r}; known presets: {sorted(FEATURE_PRESETS)}"
        ) from None


def make_extractor(preset: FeaturePreset | str, device: str = "cpu") -> LocalFeatures:
    """Build the extractor a preset names (map-image keypoint count by default)."""
    p = get_preset(preset) if isinstance(preset, str) else preset
    if p.extractor == "xfeat":
        from app.domain.features.xfeat import XFeatLocalFeatures

        return XFeatLocalFeatures(p.max_keypoints, device=device, **p.options)
    if p.extractor == "sift":
        from app.domain.features.sift import SiftLocalFeatures

        return SiftLocalFeatures(p.max_keypoints, **p.options)
    raise ValueError(f"preset {p.name!r} names an unknown extractor {p.extractor!r}")
