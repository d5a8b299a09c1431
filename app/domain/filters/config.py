"""Filter configuration: plain frozen dataclasses the services build from Settings.

Everything a stored session needs to continue is here, so a configuration round-trips
through a JSON-compatible dict (``to_dict`` / ``from_dict``) next to the belief.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from app.domain.errors import CredlocError
from app.domain.filters.motion import PROCESS_NOISE_PRESETS, ProcessNoise


class FilterStateError(CredlocError, ValueError):
    """A filter state or configuration dict that is broken, foreign or from a newer version."""

    code = "filter_state_error"


@dataclass(frozen=True, slots=True)
class InitialPrior:
    """Prior on what a single position fix does not observe.

    The heading comes from the matched map image (``heading_std`` says how much the
    query may differ from it); speed and yaw rate are unknown, hence wide.
    """

    heading_std: float = 0.3
    speed_mean: float = 0.0
    speed_std: float = 10.0
    yaw_rate_mean: float = 0.0
    yaw_rate_std: float = 0.2

    def __post_init__(self) -> None:
        _check_positive(self, ("heading_std", "speed_std", "yaw_rate_std"))


@dataclass(frozen=True, slots=True)
class SpfConfig:
    """Sigma-point filter settings.

    ``alpha=1, beta=2, kappa=0`` keeps every covariance weight non-negative (the
    predicted covariance is PSD by construction and the circular heading mean is a
    proper weighted mean); the sigma points then sit at ``sqrt(5)`` sigma.
    ``gate_level`` is the chi-square level of the NIS test; with ``reject_outliers`` a
    failing fix leaves the belief at its prior. ``restart_after`` K > 0 declares the
    track lost when K fixes in a row fail the test and restarts the filter from the
    K-th (as from a first fix): a filter pulled off by a stretch of wrong-place fixes
    can otherwise reach a state the fixes no longer correct (e.g. a spinning yaw rate,
    under which position no longer depends on it); 0 never restarts. Only fixes whose
    rms error radius is at most ``restart_max_ratio`` times the track's predicted one
    count toward (or reset) the run.
    ``max_yaw_rate`` (rad/s, None: unbounded) projects the corrected yaw-rate mean onto
    what the platform can do: one fix hundreds of metres off can otherwise wrench it
    to 10-17 rad/s, a spin under which position no longer depends on it and no later
    fix corrects it. ``min_eigenvalue`` floors P.

    ``heading_std`` (rad, None: not used, the paper's filter) makes the matched map
    image's heading a measurement of the state's heading at every fix, beside its
    position: a walker's heading after a right-angle turn is in the first fix of the
    new leg, which a position fix ~2.5 m on says only weakly. The heading of an image at
    a wrong place, or one a place across a turn, is wrong, so its likelihood is robust:
    ``(1 - heading_outlier_prob) N(heading; theta, P + heading_std^2)`` plus
    ``heading_outlier_prob`` uniform on the circle (``spf.heading_correction``).
    ``yaw_rate_time_constant`` tau (s, None: constant turn rate) lets the yaw rate's
    mean decay by ``exp(-dt / tau)`` over every prediction: without fixes the track
    runs straight instead of spinning on a yaw rate no fix pins down.
    ``speed_time_constant`` (s, None: constant speed) likewise lets the speed's mean
    revert to ``prior.speed_mean`` (a walker's pace): fixes one place (2.5 m) apart
    either way push the estimate off it, and a gap then coasts at the wrong pace.
    """

    noise: ProcessNoise = field(default_factory=ProcessNoise)
    prior: InitialPrior = field(default_factory=InitialPrior)
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    gate_level: float = 0.99
    reject_outliers: bool = False
    restart_after: int = 0
    restart_max_ratio: float = 10.0
    max_yaw_rate: float | None = None
    min_eigenvalue: float = 1e-9
    heading_std: float | None = None
    heading_outlier_prob: float = 0.1
    yaw_rate_time_constant: float | None = None
    speed_time_constant: float | None = None

    def __post_init__(self) -> None:
        _check_positive(self, ("alpha", "min_eigenvalue", "restart_max_ratio"))
        for name in ("max_yaw_rate", "heading_std", "yaw_rate_time_constant",
                     "speed_time_constant"):  # fmt: skip
            if getattr(self, name) is not None:
                _check_positive(self, (name,))
        if not 0.0 < self.heading_outlier_prob < 1.0:
            raise ValueError(
                f"heading_outlier_prob must lie in (0, 1), got {self.heading_outlier_prob!r}"
            )
        if not 0.0 < self.gate_level < 1.0:
            raise ValueError(f"gate_level must lie in (0, 1), got {self.gate_level!r}")
        k = self.restart_after
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ValueError(f"restart_after must be an int >= 0, got {k!r}")

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpfConfig:
        return _from_dict(cls, d)


@dataclass(frozen=True, slots=True)
class GsfConfig:
    """Gaussian-sum filter settings: the per-mixand SPF plus pruning and reduction.

    ``temper_weights``: a fix whose error persists with share rho (lag-1 correlation of
    consecutive fixes) adds its log-likelihood to the mixand weights scaled by
    ``(1 - rho) / (1 + rho)``, the effective share of independent evidence in an AR(1)
    stream. Untempered, a stream whose error repeats frame after frame hands the whole
    weight to the narrowest measurement component within a few frames, whichever mode
    is right (docs/filters.md). rho = 0 leaves the update exact; the mixands' Kalman
    updates are never tempered.

    ``centre_mixture`` (the product's; off in the paper's filter and in sessions stored
    before it): the error mixture's component means are offsets between the map's
    traversals (lanes, alignment), which persist along a drive and need not be those
    of a new vehicle; they are carried as persistent error (their second moment about
    zero, ``centred_error``) and the update uses the components centred at zero, which
    then differ only in width (narrow, broad, wrong place). The Gaussian model's R is
    the same second moment about zero.
    """

    spf: SpfConfig = field(default_factory=SpfConfig)
    max_components: int = 2
    prune_threshold: float = 1e-4
    temper_weights: bool = True
    centre_mixture: bool = False

    def __post_init__(self) -> None:
        if int(self.max_components) != self.max_components or self.max_components < 1:
            raise ValueError(f"max_components must be an int >= 1, got {self.max_components!r}")
        if not 0.0 <= self.prune_threshold < 1.0:
            raise ValueError(f"prune_threshold must lie in [0, 1), got {self.prune_threshold!r}")

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GsfConfig:
        return _from_dict(cls, d)


_NESTED: dict[str, type] = {"noise": ProcessNoise, "prior": InitialPrior, "spf": SpfConfig}


def _check_positive(obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def _to_dict(obj: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        out[f.name] = _to_dict(value) if f.name in _NESTED else value
    return out


def _from_dict(cls: type, d: Any) -> Any:
    if not isinstance(d, dict):
        raise FilterStateError(f"{cls.__name__} must be a dict, got {type(d).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise FilterStateError(f"{cls.__name__} has unknown keys {unknown}")
    kwargs = {k: _from_dict(_NESTED[k], v) if k in _NESTED else v for k, v in d.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise FilterStateError(f"broken {cls.__name__}: {e}") from e


# the service's and the evaluation's restart_after: after 10 fixes in a row outside the
# 99 % gate (about a second of frames) the track is taken as lost. A consistent filter
# fails 10 in a row practically never; one spun off by wrong-place fixes fails them all.
# Shorter runs are what wrong-place stretches last on the paper route (up to 9 frames):
# restarting on those jumps the track to the wrong place (docs/filters.md).
RESTART_AFTER = 10

FILTER_PRESETS: dict[str, SpfConfig] = {
    "car": SpfConfig(
        noise=PROCESS_NOISE_PRESETS["car"],
        prior=InitialPrior(heading_std=0.3, speed_mean=10.0, speed_std=5.0, yaw_rate_std=0.2),
        max_yaw_rate=1.0,  # a U-turn at walking pace; at 10 m/s, 1 g of lateral acceleration
    ),
    "pedestrian": SpfConfig(
        noise=PROCESS_NOISE_PRESETS["pedestrian"],
        prior=InitialPrior(heading_std=0.6, speed_mean=1.3, speed_std=1.0, yaw_rate_std=0.5),
        max_yaw_rate=3.0,  # turning on the spot in about a second
    ),
}


@dataclass(frozen=True, slots=True)
class ProductDefaults:
    """What a session of a motion preset runs with unless its options say otherwise.

    The paper's Table II fuses every fix (``FILTER_PRESETS`` with ``restart_after`` =
    ``RESTART_AFTER``: what ``credloc evaluate filters --paper`` runs). A session
    serves a vehicle that wants a better position than single fixes give: a fix's
    wrong-place probability is always used when its error model gives one (the SPF's
    two-component likelihood, ``filters/spf.py``; the GMM's wrong-place component in a
    GSF), ``reject_outliers`` keeps fixes failing the chi-square gate out, and
    ``restart_after`` fixes in a row failing it take the track as lost. The values are
    chosen by cross-validation over held-out traversals (docs/filters.md, "Product
    defaults").
    """

    reject_outliers: bool
    restart_after: int
    gate_level: float = 0.99
    noise_scale: float = 1.0  # the preset's process-noise stds times this
    centre_mixture: bool = False  # a GSF session's GsfConfig.centre_mixture
    heading_std: float | None = None  # SpfConfig.heading_std: the matched heading measured
    yaw_rate_time_constant: float | None = None  # SpfConfig.yaw_rate_time_constant
    speed_time_constant: float | None = None  # SpfConfig.speed_time_constant


PRODUCT_DEFAULTS: dict[str, ProductDefaults] = {
    # centre_mixture: the GMM's component means are lane offsets between the map's own
    # traversals (the demo map: 3.3-4.7 m), which a new vehicle need not have; the
    # paper crop's folds do not separate the two (<= 0.014 m; docs/filters.md,
    # "Centred mixtures: which presets")
    # heading_std, yaw_rate_time_constant: the simulated paper crop's three car folds
    # (bench/motion_cue_cv.py; two of three chose the heading, all three the decay and
    # the SPF's hypotheses for widened fixes; docs/filters.md, "Motion cues")
    "car": ProductDefaults(
        reject_outliers=False,
        restart_after=RESTART_AFTER,
        centre_mixture=True,
        heading_std=0.3,
        yaw_rate_time_constant=3.0,
    ),  # fmt: skip
    # Gardens Point, each traversal held out, chosen on the other two (docs/filters.md,
    # "Product defaults", "Motion cues"): no gate for Gaussian+SPF in every fold; the
    # motion cues (bench/motion_cue_cv.py): two folds of three chose heading 0.6 rad (the
    # prior's spread), yaw decay 3 s, speed to the preset's pace in 3 s, noise x2, the
    # lowest score over all three; the SPF's hypotheses for widened fixes are within
    # 0.03 m of one R here (the car folds chose them). Centring: one of three
    "pedestrian": ProductDefaults(
        reject_outliers=False,
        restart_after=RESTART_AFTER,
        noise_scale=2.0,
        heading_std=0.6,
        yaw_rate_time_constant=3.0,
        speed_time_constant=3.0,
    ),
}


def product_config(
    preset: str,
    gate_level: float | None = None,
    reject_outliers: bool | None = None,
    restart_after: int | None = None,
    noise_scale: float | None = None,
    defaults: ProductDefaults | None = None,
) -> SpfConfig:
    """The preset's SPF settings with its product defaults (``defaults``, else
    ``PRODUCT_DEFAULTS[preset]``); a given value overrides."""
    d = PRODUCT_DEFAULTS[preset] if defaults is None else defaults
    base = FILTER_PRESETS[preset]
    return replace(
        base,
        noise=base.noise.scaled(d.noise_scale if noise_scale is None else noise_scale),
        gate_level=d.gate_level if gate_level is None else gate_level,
        reject_outliers=d.reject_outliers if reject_outliers is None else reject_outliers,
        restart_after=d.restart_after if restart_after is None else restart_after,
        heading_std=d.heading_std,
        yaw_rate_time_constant=d.yaw_rate_time_constant,
        speed_time_constant=d.speed_time_constant,
    )


def paper_config(preset: str) -> SpfConfig:
    """The paper's Table II settings for a preset: every fix fused, the restart on."""
    return replace(FILTER_PRESETS[preset], reject_outliers=False, restart_after=RESTART_AFTER)
