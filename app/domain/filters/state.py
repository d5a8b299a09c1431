"""Immutable filter beliefs, the update record, and their exact JSON-compatible form.

A belief is the filter's whole state at one timestamp; every step returns a new one.
``bias_cov`` (2 x 2, map frame, optional) is the persistent part of the last fix's
error (``app.domain.error_model.persistence``): the filter cannot average it away, so
it is carried beside the state and added to the reported position (``summary``,
``position``), never to the state the filter propagates.
``failed_run`` counts the fixes in a row, up to this belief, that failed the chi-square
test (what ``SpfConfig.restart_after`` compares against); a passing fix resets it.
``to_dict`` writes arrays with ``tolist()`` (Python's float repr round-trips), so
``from_dict(json.loads(json.dumps(b.to_dict())))`` gives bit-identical arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.domain.errors import SessionConflict
from app.domain.filters.config import FilterStateError, GsfConfig, SpfConfig
from app.domain.filters.motion import STATE_DIM, state_mean, state_residual
from app.domain.filters.reduction import moment_match
from app.domain.types import FloatArray, Gaussian, GaussianMixture

FORMAT_VERSION = 1


class OutOfOrderMeasurement(SessionConflict, ValueError):
    """A measurement or prediction time earlier than the belief's (dt < 0)."""


@dataclass(frozen=True, slots=True)
class SpfBelief:
    """Sigma-point filter belief: a 5-D Gaussian state at ``timestamp`` (seconds)."""

    state: Gaussian
    timestamp: float
    bias_cov: FloatArray | None = None
    failed_run: int = 0

    def __post_init__(self) -> None:
        if self.state.dim != STATE_DIM:
            raise ValueError(f"SPF state must be {STATE_DIM}-D, got {self.state.dim}")
        object.__setattr__(self, "timestamp", float(self.timestamp))
        object.__setattr__(self, "bias_cov", _bias(self.bias_cov))
        object.__setattr__(self, "failed_run", _failed_run(self.failed_run))

    def summary(self) -> Gaussian:
        """The state with the persistent fix error added to its position block."""
        return _with_bias(self.state, self.bias_cov)

    def with_state(self, state: Gaussian, timestamp: float | None = None) -> SpfBelief:
        """A new state (same bias), at ``timestamp`` or this belief's time."""
        t = self.timestamp if timestamp is None else timestamp
        return SpfBelief(state, t, self.bias_cov, self.failed_run)

    def to_dict(self) -> dict[str, Any]:
        return {**_header("spf_belief"), "timestamp": self.timestamp, "state": self.state.to_dict(),
                **_bias_dict(self.bias_cov), "failed_run": self.failed_run}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpfBelief:
        _check_header(d, "spf_belief")
        try:
            return cls(Gaussian.from_dict(d["state"]), _timestamp(d), _bias_of(d),
                       d.get("failed_run", 0))  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise FilterStateError(f"broken spf_belief: {e!r}") from e


@dataclass(frozen=True, slots=True)
class GsfBelief:
    """Gaussian-sum filter belief: a mixture of 5-D Gaussians at ``timestamp``."""

    mixture: GaussianMixture
    timestamp: float
    bias_cov: FloatArray | None = None
    failed_run: int = 0

    def __post_init__(self) -> None:
        if self.mixture.dim != STATE_DIM:
            raise ValueError(f"GSF mixands must be {STATE_DIM}-D, got {self.mixture.dim}")
        object.__setattr__(self, "timestamp", float(self.timestamp))
        object.__setattr__(self, "bias_cov", _bias(self.bias_cov))
        object.__setattr__(self, "failed_run", _failed_run(self.failed_run))

    def summary(self) -> Gaussian:
        """The moment-matched Gaussian (circular heading mean), plus the persistent error."""
        m = self.mixture
        mean, cov = moment_match(m.weights, m.means, m.covs, state_residual, state_mean)
        return _with_bias(Gaussian(mean, cov), self.bias_cov)

    def reported_mixture(self) -> GaussianMixture:
        """The mixture with the persistent fix error added to every mixand's position."""
        if self.bias_cov is None:
            return self.mixture
        covs = self.mixture.covs.copy()
        covs[:, :2, :2] += self.bias_cov
        return GaussianMixture(self.mixture.weights, self.mixture.means, covs)

    def with_mixture(self, mixture: GaussianMixture, timestamp: float | None = None) -> GsfBelief:
        t = self.timestamp if timestamp is None else timestamp
        return GsfBelief(mixture, t, self.bias_cov, self.failed_run)

    def to_dict(self) -> dict[str, Any]:
        return {
            **_header("gsf_belief"),
            "timestamp": self.timestamp,
            "mixture": self.mixture.to_dict(),
            **_bias_dict(self.bias_cov),
            "failed_run": self.failed_run,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GsfBelief:
        _check_header(d, "gsf_belief")
        try:
            m = d["mixture"]
            mixture = GaussianMixture(
                np.asarray(m["weights"]), np.asarray(m["means"]), np.asarray(m["covs"])
            )
            return cls(mixture, _timestamp(d), _bias_of(d), d.get("failed_run", 0))
        except (KeyError, TypeError, ValueError) as e:
            raise FilterStateError(f"broken gsf_belief: {e!r}") from e


Belief = SpfBelief | GsfBelief


@dataclass(frozen=True, slots=True)
class Update:
    """One measurement update with its provenance (Stone Soup's ``Update``).

    Attributes
    ----------
    posterior, prior : belief after / before the update (equal when ``rejected``)
    innovation : (k,) z - z_hat (moment-matched over the mixture pairs for a GSF)
    S : (k, k) innovation covariance
    nis : innovation^T S^-1 innovation
    chi2_threshold : chi-square(k) quantile at the configured gate level
    passed : nis <= chi2_threshold
    rejected : the fix was discarded (rejection on and the test failed)
    restarted : the test failed ``restart_after`` times in a row and the posterior is a
        fresh start from this fix (``prior`` still holds the lost track)
    source : the measurement's provenance dict (error model, traversal, bin, ...)
    log_likelihood : log p(z | z_1..k-1) under the filter's predictive density
    pair_nis : (J * L,) NIS of each (state mixand, measurement component) pair, GSF only
    wrong_place_prob : posterior probability that the fix was a wrong place (an SPF fix
        with a ``wrong_place_prob`` prior; 0 otherwise)
    """

    posterior: Belief
    prior: Belief
    innovation: FloatArray
    S: FloatArray
    nis: float
    chi2_threshold: float
    passed: bool
    rejected: bool
    source: dict[str, Any] = field(default_factory=dict)
    log_likelihood: float = float("nan")
    pair_nis: FloatArray | None = None
    restarted: bool = False
    wrong_place_prob: float = 0.0


def filter_state_to_dict(config: SpfConfig | GsfConfig, belief: Belief) -> dict[str, Any]:
    """Everything needed to continue a session: configuration plus belief."""
    kind = "spf" if isinstance(config, SpfConfig) else "gsf"
    expected = SpfBelief if kind == "spf" else GsfBelief
    if not isinstance(belief, expected):
        raise TypeError(f"a {kind} config goes with a {expected.__name__}")
    return {
        **_header(f"{kind}_state"),
        "config": config.to_dict(),
        "belief": belief.to_dict(),
    }


def filter_state_from_dict(d: dict[str, Any]) -> tuple[SpfConfig | GsfConfig, Belief]:
    """Inverse of ``filter_state_to_dict``; raises FilterStateError on a bad dict."""
    kind, config, belief = filter_state_parts(d)
    return (SpfConfig if kind == "spf" else GsfConfig).from_dict(config), belief


def filter_state_parts(d: dict[str, Any]) -> tuple[str, dict[str, Any], Belief]:
    """``filter_state_from_dict`` but the config left as stored: the filter ("spf" or
    "gsf"), the config's dict and the belief, for a caller that keeps parsed configs."""
    kind = d.get("kind") if isinstance(d, dict) else None
    if kind not in ("spf_state", "gsf_state"):
        raise FilterStateError(f"not a filter state: kind={kind!r}")
    _check_header(d, kind)
    if "config" not in d or "belief" not in d:
        raise FilterStateError(f"broken {kind}: needs 'config' and 'belief'")
    if kind == "spf_state":
        return "spf", d["config"], SpfBelief.from_dict(d["belief"])
    return "gsf", d["config"], GsfBelief.from_dict(d["belief"])


def _header(kind: str) -> dict[str, Any]:
    return {"format_version": FORMAT_VERSION, "kind": kind}


def _check_header(d: Any, kind: str) -> None:
    if not isinstance(d, dict):
        raise FilterStateError(f"{kind} must be a dict, got {type(d).__name__}")
    version = d.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise FilterStateError(f"{kind} has no valid format_version (got {version!r})")
    if version > FORMAT_VERSION:
        raise FilterStateError(
            f"{kind} has format_version {version}, newer than this credloc supports "
            f"({FORMAT_VERSION}); upgrade credloc to load it"
        )
    if d.get("kind") != kind:
        raise FilterStateError(f"expected kind {kind!r}, got {d.get('kind')!r}")


def _bias(b: Any) -> FloatArray | None:
    if b is None:
        return None
    a = np.array(b, dtype=np.float64)
    if a.shape != (2, 2) or not np.all(np.isfinite(a)) or np.linalg.eigvalsh(a).min() < 0:
        raise ValueError(f"bias_cov must be a finite PSD 2 x 2 matrix, got {a.tolist()!r}")
    return a


def _failed_run(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"failed_run must be an int >= 0, got {n!r}")
    return int(n)


def _bias_dict(b: FloatArray | None) -> dict[str, Any]:
    return {} if b is None else {"bias_cov": b.tolist()}


def _bias_of(d: dict[str, Any]) -> FloatArray | None:
    return _bias(d.get("bias_cov"))


def _with_bias(g: Gaussian, b: FloatArray | None) -> Gaussian:
    if b is None:
        return g
    cov = g.cov.copy()
    cov[:2, :2] += b
    return Gaussian(g.mean, cov)


def _timestamp(d: dict[str, Any]) -> float:
    t = d["timestamp"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not np.isfinite(t):
        raise ValueError(f"timestamp must be a finite number, got {t!r}")
    return float(t)
