"""Local features (XFeat, SIFT) behind one protocol, and VLAD global descriptors."""

from app.domain.features.base import LocalFeatures, LocalFeatureSet
from app.domain.features.presets import (
    DEFAULT_PRESET,
    FEATURE_PRESETS,
    FeaturePreset,
    get_preset,
    make_extractor,
)

__all__ = [
    "DEFAULT_PRESET",
    "FEATURE_PRESETS",
    "FeaturePreset",
    "LocalFeatureSet",
    "LocalFeatures",
    "get_preset",
    "make_extractor",
]
