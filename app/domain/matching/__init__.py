"""Keypoint matching (mutual nearest neighbours) and geometric verification (MAGSAC++)."""

from app.domain.matching.base import GeometricVerifier, Matcher, PairMatches, Verification
from app.domain.matching.mutual_nn import MutualNNMatcher, match_pair
from app.domain.matching.verify import MagsacVerifier

__all__ = [
    "GeometricVerifier",
    "MagsacVerifier",
    "Matcher",
    "MutualNNMatcher",
    "PairMatches",
    "Verification",
    "match_pair",
]
