"""Gaussian-sum filter (GSF): a weighted bank of sigma-point mixands.

Every mixand is predicted and corrected by the same ``SigmaPointFilter`` (no UKF code
here). The measurement error is a mixture ``sum_l gamma_l N(mu_l, Sigma_l)`` in the map
frame, so component l says ``z - mu_l`` measures h(x) with noise ``Sigma_l``. The
update forms every (state mixand j, measurement component l) pair with weight
``w_bar_j gamma_l N(z - mu_l; z_hat_j, S_jl)``, normalises in log space, prunes and
reduces with Runnalls' method.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.domain.error_model.contours import log_sum_exp
from app.domain.filters.config import GsfConfig
from app.domain.filters.credibility import position_marginal_mixture
from app.domain.filters.integrity import gate_update, innovation_stats
from app.domain.filters.motion import (
    Odometry,
    position_of,
    select_states,
    state_mean,
    state_residual,
)
from app.domain.filters.reduction import moment_match, prune, reduce_mixture
from app.domain.filters.spf import (
    MeasurementFn,
    SigmaPointFilter,
    restart_heading,
    start_heading,
    time_step,
)
from app.domain.filters.start import StartMotion
from app.domain.filters.state import GsfBelief, Update
from app.domain.types import FloatArray, GaussianMixture, Measurement


class GaussianSumFilter:
    """GSF over s = [x, y, theta, v, theta_dot]; orchestrates a shared SPF per mixand."""

    def __init__(self, config: GsfConfig | None = None, spf: SigmaPointFilter | None = None):
        self.config = config if config is not None else GsfConfig()
        self.spf = spf if spf is not None else SigmaPointFilter(self.config.spf)

    def initialize(
        self,
        measurement: Measurement,
        heading: float | None = None,
        start: StartMotion | None = None,
    ) -> GsfBelief:
        """One mixand per error component (position z - mu_l, cov Sigma_l), then reduced;
        heading and ``start`` as in ``SigmaPointFilter.initialize``."""
        heading = start_heading(measurement, heading)
        mix, bias = self._error_of(measurement)
        moments = [
            self.spf.initial_moments(
                measurement.position - mix.means[i], mix.covs[i], heading, start
            )
            for i in range(mix.n_components)
        ]
        means = np.stack([x for x, _ in moments])
        covs = np.stack([P for _, P in moments])
        w, x, P = self._condense(mix.weights, means, covs)
        return GsfBelief(GaussianMixture(w, x, P), measurement.timestamp, bias)

    def predict(self, belief: GsfBelief, timestamp: float) -> GsfBelief:
        """Every mixand predicted to ``timestamp``; the weights are unchanged."""
        dt = time_step(belief.timestamp, timestamp)
        if dt == 0.0:
            return belief
        m = belief.mixture
        moments = [
            self.spf.predict_moments(m.means[j], m.covs[j], dt) for j in range(m.n_components)
        ]
        means = np.stack([x for x, _ in moments])
        covs = np.stack([P for _, P in moments])
        return belief.with_mixture(GaussianMixture(m.weights, means, covs), timestamp)

    def update(self, belief: GsfBelief, measurement: Measurement) -> Update:
        """Predict to the fix's time, then the (mixand x error component) update."""
        prior = self.predict(belief, measurement.timestamp)
        mix, bias = self._error_of(measurement)
        zs = measurement.position[None, :] - mix.means
        return self._update_bank(prior, zs, mix.covs, mix.weights, position_of,
                                 measurement.source, bias, measurement,
                                 measurement.heading)  # fmt: skip

    def _error_of(self, measurement: Measurement) -> tuple[GaussianMixture, FloatArray | None]:
        """The fix's white error mixture and the persistent covariance carried beside
        the state: centred (``GsfConfig.centre_mixture``) or as the paper's GSF."""
        if self.config.centre_mixture and measurement.error_mixture is not None:
            return centred_error(measurement)
        return error_mixture_of(measurement.white()), measurement.persistent_cov()

    def update_odometry(self, belief: GsfBelief, odometry: Odometry) -> Update:
        """Predict to the reading's time, then correct every mixand with speed / yaw rate."""
        prior = self.predict(belief, odometry.timestamp)
        hx = select_states(odometry.indices)
        zs, Rs = odometry.z()[None], odometry.R()[None]
        return self._update_bank(
            prior, zs, Rs, np.ones(1), hx, {"kind": "odometry"}, prior.bias_cov, None
        )

    def _update_bank(
        self,
        prior: GsfBelief,
        zs: FloatArray,
        Rs: FloatArray,
        gammas: FloatArray,
        hx: MeasurementFn,
        source: dict[str, Any],
        bias_cov: FloatArray | None,
        fix: Measurement | None,
        heading: float | None = None,
    ) -> Update:
        """The (mixand x component) update; ``fix`` None (odometry) never restarts. A
        ``heading`` (the matched image's) corrects every pair with its robust likelihood
        when ``SpfConfig.heading_std`` is set (``SigmaPointFilter.with_heading``)."""
        m = prior.mixture
        pairs = [self.spf.with_heading(self.spf.correct(m.means[j], m.covs[j], zs, Rs, hx), heading)
                 for j in range(m.n_components)]  # fmt: skip
        means = np.concatenate([c.means for c in pairs])
        covs = np.concatenate([c.covs for c in pairs])
        ys = np.concatenate([c.innovations for c in pairs])  # (J * L, k), j-major
        Ss = np.concatenate([c.S for c in pairs])
        with np.errstate(divide="ignore"):
            log_prior = (np.log(m.weights)[:, None] + np.log(gammas)[None, :]).reshape(-1)
        log_lik = np.concatenate([c.log_likelihood for c in pairs])
        log_evidence = log_sum_exp(log_prior + log_lik)  # reported untempered
        log_w = log_prior + self._evidence_share(fix) * log_lik
        y, S, nis = _matched_innovation(np.exp(log_prior - log_sum_exp(log_prior)), ys, Ss)
        cfg = self.config.spf
        g = gate_update(nis, ys.shape[1], cfg, prior.failed_run,
                        None if fix is None else fix.error.cov,
                        position_marginal_mixture(m).moment_matched().cov)  # fmt: skip
        if g.restart:
            assert fix is not None
            posterior = self.initialize(fix, restart_heading(fix, prior.summary().mean))
        elif g.rejected:
            posterior = GsfBelief(prior.mixture, prior.timestamp, prior.bias_cov, g.failed_run)
        else:
            w, x, P = self._condense(np.exp(log_w - log_sum_exp(log_w)), means, covs)
            posterior = GsfBelief(GaussianMixture(w, x, P), prior.timestamp, bias_cov,
                                  g.failed_run)  # fmt: skip
        return Update(
            posterior=posterior,
            prior=prior,
            innovation=y,
            S=S,
            nis=nis,
            chi2_threshold=g.threshold,
            passed=g.passed,
            rejected=g.rejected,
            source=dict(source),
            log_likelihood=log_evidence,
            pair_nis=np.concatenate([c.nis for c in pairs]),
            restarted=g.restart,
        )

    def _evidence_share(self, fix: Measurement | None) -> float:
        """(1 - rho) / (1 + rho) for a fix with persistent share rho when tempering; 1
        otherwise (and for odometry)."""
        if fix is None or not self.config.temper_weights:
            return 1.0
        rho = fix.persistent_fraction
        return (1.0 - rho) / (1.0 + rho)

    def _condense(
        self, weights: FloatArray, means: FloatArray, covs: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        w, x, P = prune(weights, means, covs, self.config.prune_threshold)
        w, x, P = reduce_mixture(
            w, x, P, self.config.max_components, residual=state_residual, mean=state_mean
        )
        return w / w.sum(), x, P


def error_mixture_of(measurement: Measurement) -> GaussianMixture:
    """The fix's error mixture, or its Gaussian error as a mixture: one component, or
    with a ``wrong_place_prob`` epsilon > 0 ``(1 - eps) N(error) + eps N(0, R_wp)``
    (the same two-component likelihood the SPF uses)."""
    if measurement.error_mixture is not None:
        return measurement.error_mixture
    eps, R_wp = measurement.wrong_place_prob, measurement.wrong_place_cov
    if eps <= 0.0 or R_wp is None:
        return GaussianMixture.single(measurement.error)
    e = measurement.error
    return GaussianMixture(np.array([1.0 - eps, eps]), np.stack([e.mean, np.zeros(2)]),
                           np.stack([e.cov, R_wp]))  # fmt: skip


def centred_error(measurement: Measurement) -> tuple[GaussianMixture, FloatArray | None]:
    """A fix's error mixture centred at zero, and its persistent part.

    With components ``gamma_l N(mu_l, Sigma_l)``, persistent share rho and error
    covariance C (the error model's second moment about zero; for the GMM,
    ``M + sum gamma_l Sigma_l`` over its core): the white mixture is
    ``sum gamma_l N(0, (1 - rho) Sigma_l)`` and the persistent covariance
    ``M + rho (C - M)`` with ``M = sum gamma_l mu_l mu_l^T``, the means' second moment
    about zero. A fix's total (white + persistent) second moment stays C; what moves
    is that the means' spread is one offset for the whole drive, not a choice the
    filter makes afresh at every fix.
    """
    mix = measurement.error_mixture
    assert mix is not None
    rho = measurement.persistent_fraction
    M = np.einsum("l,li,lj->ij", mix.weights, mix.means, mix.means)
    white = GaussianMixture(mix.weights, np.zeros_like(mix.means), (1.0 - rho) * mix.covs)
    bias = M + rho * (measurement.error.cov - M)
    if not np.any(bias):
        return white, None
    # M is rank one when the means lie on a line: keep it PSD through round-off
    vals, vecs = np.linalg.eigh(0.5 * (bias + bias.T))
    bias = (vecs * np.maximum(vals, 1e-12)) @ vecs.T
    return white, 0.5 * (bias + bias.T)


def _matched_innovation(
    weights: FloatArray, ys: FloatArray, Ss: FloatArray
) -> tuple[FloatArray, FloatArray, float]:
    """Moment-matched innovation of the predictive measurement mixture, and its NIS.

    With pair predictive weights ``w_bar_j gamma_l``, the predicted measurement is the
    mixture of ``N(z - y_jl, S_jl)``, so the matched innovation is ``sum w y_jl`` with
    covariance ``sum w (S_jl + (y_jl - y)(y_jl - y)^T)``.
    """
    y, S = moment_match(weights, ys, Ss)
    nis, _ = innovation_stats(y[None], S[None])
    return y, S, float(nis[0])
