"""State estimation: CTRV motion, sigma-point and Gaussian-sum filters, credibility.

Free functions do the math (``ctrv_transition``, ``unscented_transform``,
``merge_pair``, ``reduce_mixture``); ``SigmaPointFilter`` and ``GaussianSumFilter``
only orchestrate them and turn immutable beliefs into new beliefs plus an ``Update``.
"""

from app.domain.filters.base import Filter
from app.domain.filters.config import (
    FILTER_PRESETS,
    PRODUCT_DEFAULTS,
    RESTART_AFTER,
    FilterStateError,
    GsfConfig,
    InitialPrior,
    ProductDefaults,
    SpfConfig,
    paper_config,
    product_config,
)
from app.domain.filters.gsf import GaussianSumFilter
from app.domain.filters.motion import PROCESS_NOISE_PRESETS, Odometry, ProcessNoise
from app.domain.filters.spf import SigmaPointFilter
from app.domain.filters.state import (
    FORMAT_VERSION,
    GsfBelief,
    OutOfOrderMeasurement,
    SpfBelief,
    Update,
    filter_state_from_dict,
    filter_state_to_dict,
)

__all__ = [
    "FILTER_PRESETS",
    "PRODUCT_DEFAULTS",
    "RESTART_AFTER",
    "FORMAT_VERSION",
    "PROCESS_NOISE_PRESETS",
    "Filter",
    "FilterStateError",
    "GaussianSumFilter",
    "GsfBelief",
    "GsfConfig",
    "InitialPrior",
    "Odometry",
    "OutOfOrderMeasurement",
    "ProductDefaults",
    "ProcessNoise",
    "SigmaPointFilter",
    "SpfBelief",
    "SpfConfig",
    "Update",
    "filter_state_from_dict",
    "filter_state_to_dict",
    "paper_config",
    "product_config",
]
